//! Flushing subnormal floats to zero (x86's FTZ and DAZ bits of the SSE control word).
//!
//! x86 computes on subnormal operands by microcode, some hundred times slower than on normal
//! ones, and two places met them: a residual actor that has learnt to add nothing sends
//! gradients of 1e-30 and below through the learner's backward pass (a pretraining round took
//! 110 ms against 8 ms, nearly all of it in MKL's sgemm), and the distilled chooser's small
//! weights times small activations make subnormal products (a third of its time). Flushing them
//! costs no precision either can see (PyTorch's `set_flush_denormal` does the same).
//!
//! The learner sets the flush for its whole process (`flush_to_zero`), its in-process worlds
//! included. The actor binary leaves the world's physics in plain IEEE arithmetic and confines
//! the flush to the chooser's layers (`flushed`).

#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = (1 << 15) | (1 << 6);

/// The calling thread's SSE control and status word.
#[cfg(target_arch = "x86_64")]
fn read_control() -> u32 {
    let mut csr: u32 = 0;
    // SAFETY: stmxcsr writes the calling thread's MXCSR through a pointer to a live local.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags)) };
    csr
}

#[cfg(target_arch = "x86_64")]
fn write_control(csr: u32) {
    // SAFETY: ldmxcsr reads a live local into the calling thread's MXCSR; the callers only
    // change FTZ and DAZ, which change the rounding of subnormals and nothing else. Not
    // `readonly`: the compiler must take it as writing memory too, so that it moves no load
    // (and no arithmetic on what was loaded) from after it to before it.
    unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags)) };
}

/// Flushes subnormal results to zero and reads subnormal inputs as zero on the calling thread
/// from now on. Threads it creates afterwards inherit the setting (glibc copies the
/// floating-point environment to new threads), so the learner's `main` calls this before
/// libtorch starts its thread pool. Does nothing off x86-64.
pub fn flush_to_zero() {
    #[cfg(target_arch = "x86_64")]
    write_control(read_control() | FTZ_DAZ);
}

/// `f()` computed with subnormals flushed to zero, the thread's setting restored after.
///
/// The compiler does not know that the control word changes arithmetic, and may move
/// arithmetic on values held in registers across it: `f` must read its operands from memory
/// and leave its results there (as a layer reading its input and writing its output does),
/// so that the switches, across which no memory access moves, bracket its work.
#[inline]
pub fn flushed<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    let _restore = {
        let saved = read_control();
        write_control(saved | FTZ_DAZ);
        Restore(saved)
    };
    f()
}

/// Puts the thread's saved control word back when dropped, so that a panic inside `flushed`
/// that something catches leaves no flush behind on the thread.
#[cfg(target_arch = "x86_64")]
struct Restore(u32);

#[cfg(target_arch = "x86_64")]
impl Drop for Restore {
    fn drop(&mut self) {
        write_control(self.0);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn subnormal_products_are_zero_inside_flushed_and_kept_after() {
        let (tiny, half) = (std::hint::black_box(f32::MIN_POSITIVE), std::hint::black_box(0.5f32));
        let flushed = super::flushed(|| std::hint::black_box(std::hint::black_box(tiny) * half));
        assert_eq!(flushed, 0.0);
        assert!((tiny * half).is_subnormal(), "the thread's own setting is back");
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn a_panic_inside_flushed_leaves_the_setting_restored() {
        let tiny = std::hint::black_box(f32::MIN_POSITIVE);
        let caught = std::panic::catch_unwind(|| super::flushed(|| panic!("inside")));
        assert!(caught.is_err());
        assert!((tiny * std::hint::black_box(0.5f32)).is_subnormal());
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn flush_to_zero_lasts() {
        // On a thread of its own, so that no other test runs under it.
        std::thread::spawn(|| {
            super::flush_to_zero();
            let tiny = std::hint::black_box(f32::MIN_POSITIVE);
            assert_eq!(tiny * std::hint::black_box(0.5f32), 0.0);
        })
        .join()
        .unwrap();
    }
}

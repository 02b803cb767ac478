//! Flushing subnormal floats to zero.
//!
//! A residual actor that has learnt to add nothing to its advice (`[policy] residual`) sends
//! gradients of 1e-30 and below through its backward pass, and x86 computes on subnormal
//! operands by microcode: a pretraining round took 13 times as long (110 ms against 8 ms,
//! measured on this 2-core machine), nearly all of it in MKL's sgemm. Flushing them to zero
//! costs no precision that training can see (PyTorch's `set_flush_denormal` does the same).

/// Sets the calling thread's SSE control to flush subnormal results to zero and read subnormal
/// inputs as zero (FTZ and DAZ). Threads it creates afterwards inherit the setting (glibc copies
/// the floating-point environment to new threads), so `main` calls this before libtorch starts
/// its thread pool. Does nothing off x86-64.
pub fn flush_to_zero() {
    #[cfg(target_arch = "x86_64")]
    {
        const FTZ: u32 = 1 << 15;
        const DAZ: u32 = 1 << 6;
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr read and write only the calling thread's MXCSR, through a
        // pointer to a live local; FTZ and DAZ change rounding of subnormals and nothing else.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
            csr |= FTZ | DAZ;
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, readonly, preserves_flags));
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn subnormal_products_become_zero() {
        super::flush_to_zero();
        let tiny = std::hint::black_box(f32::MIN_POSITIVE);
        assert_eq!(tiny * std::hint::black_box(0.5f32), 0.0);
    }
}

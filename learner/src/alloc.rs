//! Keeping freed memory in the process.
//!
//! libtorch allocates every intermediate tensor with `malloc` and frees it at once; an update
//! round churns through about 30 MB of 0.8 MB activations. glibc's defaults give memory above
//! its trim threshold back to the kernel on `free`, so every round faults those pages in again
//! and the kernel zeroes them: 2 of 26 ms per round, measured. Raising the trim and mmap
//! thresholds keeps the pages mapped for the next round. The cost is that the learner's peak
//! heap stays resident, which a process holding a gigabyte of replay does not notice.

/// Raises glibc's trim threshold to 1 GiB and its mmap threshold to 32 MiB (its maximum), once
/// per process. Does nothing on other C libraries.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            extern "C" {
                fn mallopt(param: i32, value: i32) -> i32;
            }
            const M_TRIM_THRESHOLD: i32 = -1;
            const M_MMAP_THRESHOLD: i32 = -3;
            // SAFETY: mallopt only sets allocator tunables; both values are within glibc's ranges.
            unsafe {
                mallopt(M_TRIM_THRESHOLD, 1 << 30);
                mallopt(M_MMAP_THRESHOLD, 32 << 20);
            }
        });
    }
}

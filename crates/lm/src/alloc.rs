//! Allocator tuning for training on the CPU.
//!
//! Every op of a training step allocates tensors of a few megabytes and frees them soon
//! after. glibc serves blocks above its mmap threshold (at most 32 MiB, adjusted at run time)
//! with fresh `mmap`s and returns them with `munmap`, so each step pays a page fault and a
//! page clear for every page it touches: measured here as a third of a training step on the
//! peer-benchmark model. Raising the mmap and trim thresholds keeps freed memory in the heap
//! for reuse. The peak footprint is unchanged; only its return to the OS is deferred.

/// Keep freed memory for reuse instead of returning it to the OS (glibc only; a no-op
/// elsewhere). Call once at program start, before worker threads exist.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before other threads run.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

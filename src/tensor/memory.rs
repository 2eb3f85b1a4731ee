//! How the process's allocator treats the engine's large, short-lived buffers.
//!
//! A training step allocates and frees the same few hundred megabytes of activations and
//! gradients every time. glibc's default `malloc` serves every block over 128 KiB–32 MiB
//! (its adaptive mmap threshold) with a fresh `mmap` and returns it to the kernel on
//! `free`, so each step touches every page anew; on a virtual machine a first touch costs
//! microseconds (the PyTorch reference's `bench.py` measures ~5 µs and tunes glibc the same
//! way, through `MALLOC_*` environment variables). [`keep_freed_memory`] sets the same three
//! knobs with `mallopt`: blocks up to 32 MiB come from the heap, the heap is never trimmed,
//! and it grows in steps of 256 MiB. Peak memory is unchanged; memory freed after the peak
//! stays with the process instead of going back to the system.

/// Tells glibc to keep freed memory for reuse (see the module docs). Call once, early (the
/// `resflow` binary does, first thing). Returns whether the settings were applied: `false`
/// on targets other than Linux with glibc, where it does nothing.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes allocator parameters; these three are documented
        // (mallopt(3)) and take plain integers.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
                && libc::mallopt(libc::M_TOP_PAD, 256 << 20) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Returns the heap's free memory to the system (`malloc_trim(0)`), undoing what
/// [`keep_freed_memory`] keeps, e.g. before measuring one workload's peak memory. Returns
/// whether anything was released; does nothing off Linux/glibc.
pub fn release_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: malloc_trim only returns free heap pages to the kernel.
        unsafe { libc::malloc_trim(0) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

//! The global allocator of the binaries that train (`worker`, and
//! `coordinator`, whose local sweep runs workers in-process), and how it
//! is set for training.
//!
//! The update itself allocates nothing ([`crate::update`]), but the
//! matmul kernel (`gemm`) takes packing buffers from the heap, some 26
//! blocks a training step, and candle, where tensors are still built
//! (checkpoints, export), gives every op a fresh buffer; before the update
//! kept its buffers it freed and allocated some 800 blocks a step. glibc's
//! malloc hands such freed memory
//! back to the kernel and faults it in again on the next update: about 28
//! minor page faults per training step, and an eighth of a job's time in
//! the kernel. mimalloc keeps most of it, but by default it too purges
//! memory unused for a second, which still cost 10 faults per 100 steps; a
//! training process, whose working set is steady, purges nothing
//! ([`keep_memory`]). The allocators were measured against each other
//! (README, "worker: one (w_j, seed) job").
//!
//! `coordinator serve` keeps freed memory for [`SERVE_PURGE_DELAY_MS`]
//! instead ([`keep_memory_while_serving`]): sled gives the checkpoint
//! database a fresh 16 MiB log buffer each time one fills, about once a
//! second under the default upload budget, and with mimalloc's one-second
//! delay each came from pages handed back and faulted in again, whose
//! zeroing took 40% of the bulk thread's time and doubled heartbeat p99
//! (README, "Load", "Freshly faulted log buffers").
//!
//! Each binary declares `#[global_allocator] static GLOBAL: Allocator =
//! ALLOCATOR;` with these, so that the choice is made here once.

/// The allocator type.
pub type Allocator = mimalloc::MiMalloc;

/// The allocator value.
pub const ALLOCATOR: Allocator = mimalloc::MiMalloc;

/// mimalloc's `mi_option_purge_delay`: the 16th option of `mi_option_e`
/// in the v3 `mimalloc.h` that libmimalloc-sys builds (it has no Rust
/// constant). The test below checks it by its default, 1000 ms (v3's
/// `options.c`).
const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Makes the allocator keep the memory it has rather than hand freed pages
/// back to the OS after a delay: a process that trains reuses the same
/// blocks on every update. Called by the binaries before they train; a
/// long-lived server that only coordinates does not call it.
pub fn keep_memory() {
    // SAFETY: sets an option in mimalloc's table; valid at any time.
    unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, -1) }
}

/// How long `coordinator serve` keeps freed memory before it hands it
/// back to the OS, ms (our choice): jemalloc's default decay, long enough
/// that a log buffer freed under a steady upload is reused, short enough
/// that a burst's memory goes back within seconds of its end.
pub const SERVE_PURGE_DELAY_MS: i64 = 10_000;

/// The variable through which mimalloc reads the purge delay: one set
/// there wins over [`keep_memory_while_serving`].
pub const PURGE_DELAY_VAR: &str = "MIMALLOC_PURGE_DELAY";

/// Makes the allocator keep freed memory for [`SERVE_PURGE_DELAY_MS`]
/// before handing it back, unless [`PURGE_DELAY_VAR`] says otherwise.
/// Called by `coordinator serve`, a long-lived server that does not train.
pub fn keep_memory_while_serving() {
    if std::env::var_os(PURGE_DELAY_VAR).is_none() {
        // SAFETY: sets an option in mimalloc's table; valid at any time.
        unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, SERVE_PURGE_DELAY_MS) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_purge_delay_option_has_its_documented_default_and_is_set_for_serving_and_training() {
        // SAFETY: reads an option of mimalloc's table.
        let get = || unsafe { libmimalloc_sys::mi_option_get(PURGE_DELAY) };
        assert_eq!(get(), 1000, "options.c: purge_delay 1000 ms");
        // One test, so that no other sets the option meanwhile.
        keep_memory_while_serving();
        assert_eq!(get(), SERVE_PURGE_DELAY_MS);
        keep_memory();
        assert_eq!(get(), -1);
    }
}

//! The allocator of every program that links this library (the `jemalloc`
//! feature, on by default): jemalloc as the process's `malloc`, unprefixed,
//! so libtorch's and oneDNN's allocations go through it too.
//!
//! Why: under glibc's malloc a long `learner local` grows its heap at almost
//! every update, even with recurring bucket shapes, while jemalloc keeps it
//! flat. jemalloc's default page purging, though, gives the update's large
//! tensors back to the kernel and faults them in again at every use, which
//! slows the update down, so its options, compiled into jemalloc from
//! `.cargo/config.toml` (`JEMALLOC_SYS_WITH_MALLOC_CONF`), turn purging off:
//! no decay of dirty or muzzy pages and no separate arena for large
//! allocations. An operator's `MALLOC_CONF` environment variable still
//! overrides them option by option. The measurements: docs/RESULTS.md,
//! "Memory over a long run", and docs/results/memory/.

#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

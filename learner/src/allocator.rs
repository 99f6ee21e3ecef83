//! The allocator of every program that links this library (the `jemalloc`
//! feature, on by default): jemalloc as the process's `malloc`, unprefixed,
//! so libtorch's and oneDNN's allocations go through it too.
//!
//! Why (docs/results/memory/): under glibc's malloc a long `learner local`
//! grew its heap at almost every update (1.5 M env steps: +17 % after the
//! first 300 k even with recurring bucket shapes), while jemalloc keeps it
//! within ±10 %. jemalloc's default page purging, though, gave the update's
//! large tensors back to the kernel and faulted them in again at every use
//! (4.9 M page faults and 24 % more time per update than glibc), so its
//! options, compiled into jemalloc from `.cargo/config.toml`
//! (`JEMALLOC_SYS_WITH_MALLOC_CONF`), turn purging off: no decay of dirty or
//! muzzy pages and no separate arena for large allocations (0.14 M faults,
//! no slower than glibc). An operator's `MALLOC_CONF` environment variable
//! still overrides them option by option.

#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

//! The `neuropilot` command line: thin dispatch to the library (see [`cli`]).

mod cli;

use clap::Parser;

// A plant link per plant process means threads that come and go; glibc keeps what they freed in
// per-thread arenas, mimalloc (tuned below) returns it.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Commit arena memory as it is used and purge freed pages after 5 ms: with mimalloc's defaults
/// (eager commit, 10 ms) the soak's RSS sat near 170 MB, so tuned at 70 MB and flat, with more
/// ticks than glibc's allocator gave (docs/security.md). It runs before `main` (from
/// `.init_array`) because the first allocation reserves mimalloc's first arena; `MIMALLOC_*`
/// variables still override.
#[cfg(target_os = "linux")]
extern "C" fn tune_allocator() {
    // `mi_option_arena_eager_commit` and `mi_option_purge_delay` in mimalloc's `mi_option_e` (the
    // same in its versions 2 and 3; the sys crate is pinned)
    const ARENA_EAGER_COMMIT: libmimalloc_sys::mi_option_t = 4;
    const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    for (option, value, env) in [
        (ARENA_EAGER_COMMIT, 0, c"MIMALLOC_ARENA_EAGER_COMMIT"),
        (PURGE_DELAY, 5, c"MIMALLOC_PURGE_DELAY"),
    ] {
        // SAFETY: getenv of a constant name, and a plain integer option set before any thread
        // exists
        unsafe {
            if libc::getenv(env.as_ptr()).is_null() {
                libmimalloc_sys::mi_option_set(option, value);
            }
        }
    }
}

#[cfg(target_os = "linux")]
#[used]
#[unsafe(link_section = ".init_array")]
static TUNE_ALLOCATOR: extern "C" fn() = tune_allocator;

fn main() -> anyhow::Result<()> {
    cli::Cli::parse().run()
}

//! `mast3r-nav`: the MASt3R-Nav command line. With no arguments (or `serve`) it runs the
//! navigation server and dashboard ([`mnav_server`]) with a simulated robot; the other commands
//! are the map pipeline (`map`), MASt3R on two images (`match`), the simulator (`sim`,
//! `sim-robot`), robot tools (`robot`), training (`train`), evaluation (`eval`) and benchmarks
//! (`bench`), one module each.

mod args;
mod bench;
mod cli;
mod eval;
mod map;
mod matching;
mod output;
mod robot;
mod sim;
mod train;

fn main() -> std::process::ExitCode {
    keep_freed_memory_mapped();
    cli::main_entry()
}

/// MASt3R's forward pass allocates and frees buffers of up to 100 MB. glibc serves each of those
/// with a fresh `mmap` and unmaps it on free, so every pass faults in (and zeroes) gigabytes of
/// pages again: measured here, that was 45% of the DPT heads' time and a quarter of a whole pass.
/// Serving every allocation from the heap, and never trimming the heap, keeps freed memory mapped
/// for the next pass; the price is that a process keeps its peak heap.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn keep_freed_memory_mapped() {
    // SAFETY: `mallopt` only sets allocator parameters; this runs first thing in `main`, before
    // any other thread exists. Its return value (0 = parameter refused) leaves the default
    // behaviour, which is correct, only slower.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        // -1: never trim (the documented way; any finite value lets a pass's freed top go).
        libc::mallopt(libc::M_TRIM_THRESHOLD, -1);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory_mapped() {}

//! Helpers shared by the CLI tests: free loopback ports and a simulated robot process.

// Each test file uses a part of these.
#![allow(dead_code)]

use std::process::{Child, Command, Stdio};

/// A free TCP port on 127.0.0.1.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind a loopback port")
        .local_addr()
        .expect("its address")
        .port()
}

/// A child process that is killed when the test ends, however it ends.
pub struct Process(pub Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `mast3r-nav sim-robot` in a small house with a 96×72 camera, listening on `endpoint`.
pub fn sim_robot(endpoint: &str, extra: &[&str]) -> Process {
    let child = Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .args([
            "sim-robot",
            "--scene",
            "procedural:3:small",
            "--width",
            "96",
            "--height",
            "72",
        ])
        .args(["--listen", endpoint])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .expect("start sim-robot");
    Process(child)
}

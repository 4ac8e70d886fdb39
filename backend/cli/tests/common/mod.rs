//! Helpers shared by the CLI tests: free loopback ports and a simulated robot process.

// Each test file uses a part of these.
#![allow(dead_code)]

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mnav_tests::http;
use serde_json::Value;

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
    sim_robot_with(&[&["--listen", endpoint], extra].concat())
}

/// `mast3r-nav sim-robot` in a small house with a 96×72 camera, with these zenoh (and other) flags.
pub fn sim_robot_with(flags: &[&str]) -> Process {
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
        .args(flags)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .expect("start sim-robot");
    Process(child)
}

/// `mast3r-nav serve` as a child process, killed when dropped.
pub struct Serve {
    pub child: Child,
    pub addr: String,
}

impl Serve {
    pub fn start(data: &std::path::Path) -> Self {
        Self::start_with(data, &[])
    }

    pub fn start_with(data: &std::path::Path, extra: &[&str]) -> Self {
        Self::spawn(
            Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
                .args(["serve", "--port", "0", "--zenoh-port", "0", "--data"])
                .arg(data)
                .args(extra),
        )
    }

    /// Starts `command` (a server) and reads the address from its first line.
    pub fn spawn(command: &mut Command) -> Self {
        let (child, addr) = mnav_tests::spawn_server(command);
        Self { child, addr }
    }

    pub fn ok(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let text = body.map(|b| b.to_string());
        let reply = http(&self.addr, method, path, text.as_deref()).unwrap();
        assert!(
            (200..300).contains(&reply.status),
            "{method} {path}: {} {}",
            reply.status,
            String::from_utf8_lossy(&reply.body)
        );
        if reply.body.is_empty() {
            Value::Null
        } else {
            reply.json()
        }
    }

    pub fn wait_for(&self, what: &str, mut check: impl FnMut(&Self) -> bool) {
        mnav_tests::wait_for(what, Duration::from_secs(60), || check(self));
    }

    /// Turns the robot in place by teleop (a frame every 15 degrees or so) until `done` holds;
    /// fails the test after `timeout`, saying what `done` last saw.
    pub fn turn_until(&self, timeout: Duration, mut done: impl FnMut(&Self) -> Result<(), String>) {
        let start = Instant::now();
        loop {
            let seen = match done(self) {
                Ok(()) => return,
                Err(seen) => seen,
            };
            assert!(start.elapsed() < timeout, "timed out: {seen}");
            self.ok(
                "POST",
                "/api/v1/teleop",
                Some(serde_json::json!({"linear": 0.0, "angular": 1.0})),
            );
            std::thread::sleep(Duration::from_millis(60));
        }
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

//! What the server promises about its data folder, tried with real failures: a 4 MiB tmpfs that
//! fills up (in a mount namespace of the test's own, so nothing outlives it), a data folder deleted
//! while recording, and a killed map build's leftovers.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::Serve;
use mnav_tests::http;
use serde_json::json;

const EXE: &str = env!("CARGO_BIN_EXE_mast3r-nav");

/// A process holding a private mount namespace with a 4 MiB tmpfs mounted at `dir`; servers join
/// it with `nsenter`. Killed (and the tmpfs with it) when dropped.
struct SmallDisk {
    holder: Child,
    dir: std::path::PathBuf,
}

impl SmallDisk {
    fn new(dir: &std::path::Path) -> Self {
        let mut holder = Command::new("unshare")
            .args(["--mount", "--propagation", "private", "sh", "-c"])
            .arg(r#"mount -t tmpfs -o size=4m tmpfs "$0" && echo mounted && exec sleep 600"#)
            .arg(dir)
            .stdout(Stdio::piped())
            .spawn()
            .expect("unshare (util-linux) runs the tmpfs holder");
        let mut line = String::new();
        std::io::BufRead::read_line(
            &mut std::io::BufReader::new(holder.stdout.take().unwrap()),
            &mut line,
        )
        .unwrap();
        assert_eq!(
            line.trim(),
            "mounted",
            "mounting a tmpfs needs root (CI runs as root)"
        );
        Self {
            holder,
            dir: dir.to_path_buf(),
        }
    }

    /// A command run inside the namespace.
    fn command(&self, program: &str) -> Command {
        let mut c = Command::new("nsenter");
        c.args(["-t", &self.holder.id().to_string(), "-m", "--", program]);
        c
    }

    fn serve(&self, extra: &[&str]) -> Serve {
        Serve::spawn(
            self.command(EXE)
                .args(mnav_tests::SERVE_ON_FREE_PORTS)
                .arg("--data")
                .arg(&self.dir)
                .args(extra),
        )
    }

    /// Fills what is left of the disk.
    fn fill(&self) {
        let _ = self
            .command("sh")
            .arg("-c")
            .arg(r#"cat /dev/zero > "$0/filler" 2>/dev/null; sync"#)
            .arg(&self.dir)
            .status()
            .unwrap();
    }

    fn free_space(&self) {
        assert!(
            self.command("rm")
                .arg(self.dir.join("filler"))
                .status()
                .unwrap()
                .success()
        );
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = self.holder.kill();
        let _ = self.holder.wait();
    }
}

fn connected(s: &Serve) -> bool {
    s.ok("GET", "/api/v1/robots", None)[0]["connected"] == json!(true)
}

fn sigterm(mut server: Serve) {
    let pid = server.child.id().to_string();
    Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    let start = Instant::now();
    while server.child.try_wait().unwrap().is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "still running after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_full_disk_refuses_writes_clearly_stops_recordings_and_still_starts() {
    let mount = tempfile::tempdir().unwrap();
    let disk = SmallDisk::new(mount.path());
    let server = disk.serve(&["--min-free-mib", "0"]);
    server.wait_for("the robot", connected);
    let status = server.ok("GET", "/api/v1/recordings", None);
    assert_eq!(status, json!([]));
    let id = server.ok("POST", "/api/v1/recordings", None)["id"]
        .as_i64()
        .unwrap();
    disk.fill();
    // Stopping always stops, whatever the disk.
    let stopped = http(
        &server.addr,
        "POST",
        &format!("/api/v1/recordings/{id}/stop"),
        None,
    )
    .unwrap();
    assert_eq!(stopped.status, 200, "{}", String::from_utf8_lossy(&stopped.body));
    assert_eq!(stopped.json()["state"], "stopped");
    assert_eq!(
        server.ok("GET", &format!("/api/v1/recordings/{id}"), None)["state"],
        "stopped"
    );
    // Writes are refused with the reason; reading and driving go on.
    let refused = http(&server.addr, "POST", "/api/v1/recordings", None).unwrap();
    assert_eq!(refused.status, 507, "{}", String::from_utf8_lossy(&refused.body));
    assert!(
        refused.json()["reason"].as_str().unwrap().contains("full"),
        "{:?}",
        refused.json()
    );
    server.ok(
        "POST",
        "/api/v1/teleop",
        Some(json!({"linear": 0.1, "angular": 0.0})),
    );
    sigterm(server);

    // A restart on the full disk: it starts, browses and drives, and says why it will not record.
    let server = disk.serve(&["--min-free-mib", "1"]);
    server.wait_for("the robot", connected);
    let recordings = server.ok("GET", "/api/v1/recordings", None);
    assert_eq!(recordings[0]["id"], id, "{recordings}");
    // Its stop could not be written before the restart: it shows as interrupted, not running.
    assert_eq!(recordings[0]["state"], "interrupted", "{recordings}");
    server.ok(
        "POST",
        "/api/v1/teleop",
        Some(json!({"linear": 0.1, "angular": 0.0})),
    );
    let refused = http(&server.addr, "POST", "/api/v1/recordings", None).unwrap();
    assert_eq!(refused.status, 507);
    let health = server.ok("GET", "/api/v1/health", None);
    assert_eq!(health["status"], "ok");
    disk.free_space();
    // Below the margin a running recording stops by itself, marked.
    let id = server.ok("POST", "/api/v1/recordings", None)["id"]
        .as_i64()
        .unwrap();
    server.turn_until(Duration::from_secs(90), |server| {
        let row = server.ok("GET", &format!("/api/v1/recordings/{id}"), None);
        if row["state"] == "stopped" {
            assert!(row["note"].as_str().unwrap().contains("disk"), "{row}");
            Ok(())
        } else {
            Err(format!("never stopped: {row}"))
        }
    });
}

#[test]
fn deleting_the_data_folder_stops_the_recording_with_an_error() {
    let parent = tempfile::tempdir().unwrap();
    let data = parent.path().join("data");
    let server = Serve::start(&data);
    server.wait_for("the robot", connected);
    let id = server.ok("POST", "/api/v1/recordings", None)["id"]
        .as_i64()
        .unwrap();
    std::fs::remove_dir_all(&data).unwrap();
    let start = Instant::now();
    loop {
        let row = server.ok("GET", &format!("/api/v1/recordings/{id}"), None);
        if row["state"] == "stopped" {
            assert!(row["note"].as_str().unwrap().contains("gone"), "{row}");
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "still recording: {row}"
        );
        server.ok(
            "POST",
            "/api/v1/teleop",
            Some(json!({"linear": 0.0, "angular": 1.0})),
        );
        std::thread::sleep(Duration::from_millis(60));
    }
    let refused = http(&server.addr, "POST", "/api/v1/recordings", None).unwrap();
    assert_eq!(refused.status, 503, "{}", String::from_utf8_lossy(&refused.body));
    assert!(refused.json()["reason"].as_str().unwrap().contains("gone"));
}

#[test]
fn a_killed_map_build_leaves_nothing_behind_after_a_restart() {
    let data = tempfile::tempdir().unwrap();
    // What a build killed mid-write leaves: its job folder with a half-written temporary file.
    {
        let server = Serve::start(data.path());
        server.wait_for("the robot", connected);
    }
    let job = data.path().join("maps/job-7");
    std::fs::create_dir_all(job.join("pointmaps")).unwrap();
    std::fs::write(job.join("pointmaps/.000003.npy.tmp-4242-3"), vec![0u8; 4096]).unwrap();
    std::fs::write(job.join("meta.json"), b"{").unwrap();
    std::fs::create_dir_all(data.path().join("recordings/99/frames")).unwrap();
    std::fs::write(data.path().join("recordings/99/frames/.000000.png.tmp-1-0"), b"x").unwrap();
    let server = Serve::start(data.path());
    server.wait_for("the robot", connected);
    assert!(!job.exists(), "the unfinished map folder is still there");
    assert!(!data.path().join("recordings/99").exists());
    // A second server on the same folder is refused, naming the reason.
    let second = Command::new(EXE)
        .args(["serve", "--port", "0", "--zenoh-port", "0", "--data"])
        .arg(data.path())
        .output()
        .unwrap();
    assert!(!second.status.success());
    assert!(
        String::from_utf8_lossy(&second.stderr).contains("in use by another"),
        "{second:?}"
    );
}

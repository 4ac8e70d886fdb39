//! The robot link across processes on loopback: `mast3r-nav sim-robot` in one process, a driver and
//! observers in others (this test through mnav-robot, and the `robot` subcommands).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mnav_robot::config::ZenohOptions;
use mnav_robot::keys::{KeyStyle, MessageType, RobotTopics};
use mnav_robot::link::{LinkOptions, RobotLink, VelocityCommand, ZenohRobotLink};
use mnav_robot::msgs::{Odometry, RosMessage};
use mnav_robot::node::{RosNode, TopicSubscription};
use mnav_robot::rmw::Qos;

const EXE: &str = env!("CARGO_BIN_EXE_mast3r-nav");

fn mast3r_nav(args: &[&str]) -> String {
    let out = Command::new(EXE).args(args).output().expect("run mast3r-nav");
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn wait_until(timeout: Duration, done: impl FnMut() -> bool) -> bool {
    mnav_tests::wait_until(timeout, Duration::from_millis(20), done)
}

type OdometryLog = Arc<Mutex<Vec<Odometry>>>;

/// Records every odometry message the robot publishes, as a second observer would.
fn record_odometry(node: &RosNode, namespace: &str) -> (OdometryLog, TopicSubscription) {
    let log: OdometryLog = Arc::default();
    let l = log.clone();
    let topics = RobotTopics::new(namespace).unwrap();
    let subscription = node
        .subscribe(
            &topics.odom,
            MessageType::of::<Odometry>(),
            Qos::DEFAULT,
            move |r| {
                l.lock().unwrap().push(Odometry::from_cdr(&r.payload).unwrap());
            },
        )
        .unwrap();
    (log, subscription)
}

fn position(o: &Odometry) -> [f64; 2] {
    [o.pose.pose.position.x, o.pose.pose.position.y]
}

/// Checks that the robot stood still in every odometry message stamped more than 250 ms (and a
/// little delivery slack) after `last_command_ns`, and that there are enough such messages.
fn assert_stopped_after(log: &OdometryLog, last_command_ns: i64) {
    let quiet_after = last_command_ns + 250_000_000 + 30_000_000;
    let log = log.lock().unwrap();
    let after: Vec<&Odometry> = log
        .iter()
        .filter(|o| o.header.stamp.as_nanoseconds() > quiet_after)
        .collect();
    assert!(
        after.len() >= 4,
        "odometry kept coming: {} messages after",
        after.len()
    );
    let rest = position(after[0]);
    for o in &after {
        assert_eq!(
            o.twist.twist.linear.x, 0.0,
            "stopped within 250 ms of the last command: {o:?}"
        );
        assert_eq!(position(o), rest, "and stays put");
    }
}

#[test]
fn sim_robot_moves_when_driven_and_stops_when_the_driver_vanishes() {
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let _robot = common::sim_robot(&endpoint, &[]);
    let (session, _) = mnav_robot::open_session(&ZenohOptions::connecting(endpoint)).unwrap();
    let observer = RosNode::new(&session, KeyStyle::Bridge, "", "observer").unwrap();
    let (log, _subscription) = record_odometry(&observer, "");

    let link = ZenohRobotLink::open(&session, LinkOptions::default()).unwrap();
    let mut frame = link
        .wait_for_frame(0, Duration::from_secs(60))
        .unwrap()
        .expect("a camera frame from the robot process");
    assert_eq!((frame.width, frame.height), (96, 72));
    // Camera and camera_info are separate topics: the very first frame may beat the first
    // camera_info, but the frames after it must carry the intrinsics.
    let deadline = Instant::now() + Duration::from_secs(5);
    while frame.intrinsics.is_none() && Instant::now() < deadline {
        if let Some(next) = link
            .wait_for_frame(frame.sequence, Duration::from_secs(1))
            .unwrap()
        {
            frame = next;
        }
    }
    assert!(frame.intrinsics.is_some(), "camera_info came too");
    assert!(wait_until(Duration::from_secs(10), || link.odometry().is_some()));
    let start = link.odometry().unwrap().pose();

    let until = Instant::now() + Duration::from_millis(1500);
    let mut last_command_ns = 0;
    while Instant::now() < until {
        link.send_velocity(VelocityCommand {
            linear: 0.3,
            angular: 0.2,
        })
        .unwrap();
        last_command_ns = mnav_robot::wall_clock_ns();
        std::thread::sleep(Duration::from_millis(50));
    }
    let moved = link.odometry().unwrap();
    let distance = (moved.pose().translation.vector - start.translation.vector).norm();
    assert!(
        distance > 0.15,
        "the robot moved {distance:.3} m in 1.5 s at 0.3 m/s"
    );
    assert!(
        start.rotation.angle_to(&moved.pose().rotation) > 0.1,
        "and turned left: {:?} -> {:?}",
        start,
        moved.pose()
    );
    assert!(
        link.connection().all_fresh(Duration::from_millis(500)),
        "{:?}",
        link.connection()
    );
    // The driver goes away without a word: no stop command, its publisher undeclared.
    drop(link);
    std::thread::sleep(Duration::from_millis(1000));
    assert_stopped_after(&log, last_command_ns);
}

#[test]
fn robot_commands_list_echo_and_drive_an_rmw_robot() {
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let _robot = common::sim_robot(
        &endpoint,
        &["--style", "rmw", "--namespace", "robot1", "--rate", "20"],
    );
    let style = KeyStyle::RMW;
    let (session, _) = mnav_robot::open_session(&ZenohOptions::connecting(endpoint.clone())).unwrap();
    let observer = RosNode::new(&session, style, "robot1", "observer").unwrap();
    let (log, _subscription) = record_odometry(&observer, "robot1");
    assert!(
        wait_until(Duration::from_secs(60), || log.lock().unwrap().len() >= 3),
        "the robot process publishes odometry"
    );
    let connect = ["--connect", endpoint.as_str()];

    // `robot list`: the topics with their types, and the ROS graph from liveliness tokens.
    let mut args = vec!["robot", "list", "--for", "1.5s", "--json"];
    args.extend(connect);
    let stdout = mast3r_nav(&args);
    let listing: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let odom = &listing["topics"]["/robot1/odom"];
    assert_eq!(
        odom["types"],
        serde_json::json!(["nav_msgs/msg/Odometry"]),
        "{listing}"
    );
    assert_eq!(odom["styles"], serde_json::json!(["rmw"]));
    assert!(odom["publishers"].as_u64().unwrap() >= 1, "{listing}");
    assert!(odom["rate_hz"].as_f64().unwrap() > 10.0, "{listing}");
    let info = &listing["topics"]["/robot1/camera/camera_info"];
    assert_eq!(info["types"], serde_json::json!(["sensor_msgs/msg/CameraInfo"]));
    let cmd = &listing["topics"]["/robot1/cmd_vel"];
    assert!(cmd["subscribers"].as_u64().unwrap() >= 1, "{listing}");
    let nodes = listing["nodes"].as_array().unwrap();
    assert!(
        nodes.contains(&serde_json::json!("/robot1/mast3r_nav_sim_robot")),
        "{listing}"
    );

    // `robot echo`: decoded messages, as JSON lines.
    let mut args = vec![
        "robot",
        "echo",
        "camera/camera_info",
        "--namespace",
        "robot1",
        "--style",
        "rmw",
        "--count",
        "2",
        "--for",
        "20s",
        "--json",
    ];
    args.extend(connect);
    let stdout = mast3r_nav(&args);
    let lines: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2, "{stdout}");
    assert_eq!(lines[0]["width"], 96);
    assert_eq!(lines[0]["k"][2], 47.5, "cx in ROS's pixel-centre convention");
    let mut args = vec![
        "robot",
        "echo",
        "/robot1/odom",
        "--style",
        "rmw",
        "--count",
        "1",
        "--for",
        "20s",
    ];
    args.extend(connect);
    let yaml = mast3r_nav(&args);
    assert!(yaml.contains("child_frame_id: base_link"), "{yaml}");
    assert!(yaml.contains("covariance: '<36 values>'"), "{yaml}");

    // `robot drive`: a third process drives; this one watches the odometry.
    let before = position(log.lock().unwrap().last().unwrap());
    let mut args = vec![
        "robot",
        "drive",
        "--linear",
        "0.3",
        "--angular",
        "0",
        "--for",
        "1.5s",
        "--namespace",
        "robot1",
        "--style",
        "rmw",
    ];
    args.extend(connect);
    let stdout = mast3r_nav(&args);
    assert!(
        stdout.contains("commands on 0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_"),
        "{stdout}"
    );
    let after = position(log.lock().unwrap().last().unwrap());
    let distance = (after[0] - before[0]).hypot(after[1] - before[1]);
    assert!(distance > 0.2, "`robot drive` moved the robot {distance:.3} m");
    // drive ends with zero velocity: the robot stops at once, before its watchdog would.
    std::thread::sleep(Duration::from_millis(400));
    let stopped = log.lock().unwrap().last().unwrap().clone();
    assert_eq!(stopped.twist.twist.linear.x, 0.0, "{stopped:?}");
}

#[test]
fn drive_without_velocities_off_a_terminal_is_an_error() {
    let out = Command::new(EXE)
        .args(["robot", "drive", "--connect", "tcp/127.0.0.1:9"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("give --linear/--angular"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let help = mast3r_nav(&["robot", "drive", "--help"]);
    assert!(
        help.contains("--for <DURATION>") && help.contains("--style"),
        "{help}"
    );
    let help = mast3r_nav(&["sim-robot", "--help"]);
    assert!(
        help.contains("--rate") && help.contains("--zenoh-config"),
        "{help}"
    );
}

#[test]
fn robot_list_counts_the_publishers_of_bridge_style_topics() {
    // Two bridge-style robots on one endpoint: the same keys, two publishers each.
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let _first = common::sim_robot(&endpoint, &[]);
    let _second = common::Process(
        Command::new(EXE)
            .args([
                "sim-robot",
                "--scene",
                "procedural:4:small",
                "--width",
                "96",
                "--height",
                "72",
            ])
            .args(["--connect", endpoint.as_str(), "--listen", "tcp/127.0.0.1:0"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .expect("start a second sim-robot"),
    );
    let args = [
        "robot",
        "list",
        "--for",
        "2s",
        "--json",
        "--connect",
        endpoint.as_str(),
    ];
    let found = wait_until(Duration::from_secs(60), || {
        let stdout = mast3r_nav(&args);
        let listing: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
        listing["topics"]["/odom"]["publishers"] == 2
    });
    let stdout = mast3r_nav(&["robot", "list", "--for", "2s", "--connect", endpoint.as_str()]);
    assert!(found, "{stdout}");
    assert!(stdout.contains("more than one publisher"), "{stdout}");
}

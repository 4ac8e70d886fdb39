//! The link and the simulated robot on real zenoh sessions: in one session (the server's in-process
//! set-up) and across two sessions joined over loopback TCP, in both key styles.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mnav_robot::config::ZenohOptions;
use mnav_robot::keys::{self, KeyStyle, MessageType, TypeHashMode};
use mnav_robot::link::{FrameSource, LinkOptions, RobotLink, VelocityCommand, ZenohRobotLink};
use mnav_robot::msgs::{Odometry, RosMessage};
use mnav_robot::node::RosNode;
use mnav_robot::rmw::{self, Attachment, GraphEntityKind, Qos};
use mnav_robot::sim_node::{SimRobotNode, SimRobotOptions};
use mnav_sim::SceneSource;
use mnav_sim::realtime::{RealTimeConfig, RealTimeRobot};
use mnav_sim::render::CameraSpec;
use mnav_sim::robot::RobotSpec;
use zenoh::Wait;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn robot(rate_hz: f32) -> RealTimeRobot {
    let scene = "procedural:2:small"
        .parse::<SceneSource>()
        .unwrap()
        .build()
        .unwrap();
    let spec = RobotSpec::default();
    let start = mnav_sim::route::default_start(&scene, &spec).unwrap();
    let camera = CameraSpec {
        width: 64,
        height: 48,
        ..CameraSpec::default()
    };
    let config = RealTimeConfig {
        rate_hz,
        ..RealTimeConfig::default()
    };
    RealTimeRobot::new(scene, spec, camera, config, start, 0.0)
}

fn isolated_session() -> zenoh::Session {
    mnav_robot::open_session(&ZenohOptions::isolated()).unwrap().0
}

/// Two sessions of this process joined over loopback TCP.
fn joined_sessions() -> (zenoh::Session, zenoh::Session) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (a, _) = mnav_robot::open_session(&ZenohOptions::listening(endpoint.clone())).unwrap();
    let (b, _) = mnav_robot::open_session(&ZenohOptions::connecting(endpoint)).unwrap();
    (a, b)
}

fn wait_until(timeout: Duration, done: impl FnMut() -> bool) -> bool {
    mnav_tests::wait_until(timeout, Duration::from_millis(10), done)
}

/// Every odometry message of a topic, with its attachment, as received.
type OdometryLog = Arc<Mutex<Vec<(Odometry, Option<Attachment>, String)>>>;

fn record_odometry(node: &RosNode, namespace: &str) -> (OdometryLog, mnav_robot::node::TopicSubscription) {
    let log: OdometryLog = Arc::default();
    let l = log.clone();
    let topics = keys::RobotTopics::new(namespace).unwrap();
    let subscription = node
        .subscribe(
            &topics.odom,
            MessageType::of::<Odometry>(),
            Qos::DEFAULT,
            move |r| {
                let odometry = Odometry::from_cdr(&r.payload).unwrap();
                let attachment = r.attachment.map(|a| a.unwrap());
                l.lock().unwrap().push((odometry, attachment, r.key.to_string()));
            },
        )
        .unwrap();
    (log, subscription)
}

/// Drives forward for `drive`, then goes silent: the robot must have moved, and every odometry
/// stamped more than 250 ms (plus delivery slack) after the last command shows it standing still.
fn drive_then_vanish(link: &ZenohRobotLink, log: &OdometryLog, drive: Duration) {
    assert!(
        wait_until(Duration::from_secs(20), || link.odometry().is_some()),
        "odometry arrives"
    );
    let start = link.odometry().unwrap().pose();
    let until = Instant::now() + drive;
    let mut last_sent_ns = 0;
    while Instant::now() < until {
        link.send_velocity(VelocityCommand {
            linear: 0.3,
            angular: 0.0,
        })
        .unwrap();
        last_sent_ns = mnav_robot::wall_clock_ns();
        std::thread::sleep(Duration::from_millis(50));
    }
    let moved = link.odometry().unwrap().pose();
    let distance = (moved.translation.vector - start.translation.vector).norm();
    assert!(
        distance > 0.1,
        "driving at 0.3 m/s for {drive:?} moved only {distance:.3} m"
    );
    // The driver is gone. Watch for a while.
    std::thread::sleep(Duration::from_millis(900));
    let quiet_after = last_sent_ns + 250_000_000 + 20_000_000;
    let log = log.lock().unwrap();
    let after: Vec<&Odometry> = log
        .iter()
        .map(|(o, _, _)| o)
        .filter(|o| o.header.stamp.as_nanoseconds() > quiet_after)
        .collect();
    assert!(
        after.len() >= 4,
        "odometry kept coming after the driver left: {}",
        after.len()
    );
    let rest = after[0].pose.pose.position;
    for o in &after {
        assert_eq!(o.twist.twist.linear.x, 0.0, "stopped within 250 ms: {o:?}");
        assert_eq!(o.pose.pose.position, rest, "and stays put");
    }
    // Before that, it was moving.
    assert!(log.iter().any(|(o, _, _)| o.twist.twist.linear.x > 0.25));
}

#[test]
fn in_process_robot_moves_when_driven_and_stops_without_commands() {
    let session = isolated_session();
    let sim = SimRobotNode::spawn(&session, robot(10.0), SimRobotOptions::default()).unwrap();
    let link = ZenohRobotLink::open(&session, LinkOptions::default()).unwrap();
    let observer = RosNode::new(&session, KeyStyle::Bridge, "", "observer").unwrap();
    let (log, _subscription) = record_odometry(&observer, "");
    drive_then_vanish(&link, &log, Duration::from_millis(1200));
    let stats = sim.shutdown().unwrap();
    assert!(stats.commands >= 10, "{stats:?}");
    assert!(stats.frames >= 15, "{stats:?}");
    assert!(
        log.lock()
            .unwrap()
            .iter()
            .all(|(_, attachment, key)| attachment.is_none() && key == "odom")
    );
}

#[test]
fn camera_frames_carry_the_ground_truth_pose_they_were_rendered_at() {
    let start = robot(10.0).pose();
    // In-process, and across two sessions over TCP.
    let (a, b) = joined_sessions();
    for (sim_session, link_session) in [(isolated_session(), None), (a, Some(b))] {
        let sim = SimRobotNode::spawn(&sim_session, robot(10.0), SimRobotOptions::default()).unwrap();
        let link = ZenohRobotLink::open(
            link_session.as_ref().unwrap_or(&sim_session),
            LinkOptions::default(),
        )
        .unwrap();
        let mut frame = None;
        assert!(
            wait_until(Duration::from_secs(20), || {
                frame = link.latest_frame().unwrap().filter(|f| f.ground_truth.is_some());
                frame.is_some()
            }),
            "a frame with its ground truth"
        );
        // Standing still at the start: the ground truth is the start, exactly in position.
        let pose = mnav_robot::sim_node::ground_truth_pose(&frame.unwrap().ground_truth.unwrap());
        assert_eq!((pose.x, pose.z), (start.x, start.z));
        assert!((pose.yaw - start.yaw).abs() < 1e-6, "{pose:?} vs {start:?}");
        sim.shutdown().unwrap();
    }
}

#[test]
fn camera_frames_carry_their_depth_to_the_millimetre_and_none_when_it_is_off() {
    let at_start = robot(10.0);
    let mut rendered = mnav_sim::render::Frame::default();
    mnav_sim::render::Renderer::new().render(
        at_start.scene(),
        at_start.camera(),
        &at_start.pose(),
        &mut rendered,
    );
    let size = mnav_core::ImageSize::new(rendered.width, rendered.height);
    let expected = mnav_core::DepthImage::from_metres(size, rendered.depth.clone())
        .unwrap()
        .to_millimetres();
    assert!(expected.iter().filter(|&&mm| mm > 0).count() > expected.len() / 2);
    for publish_depth in [true, false] {
        let session = isolated_session();
        let options = SimRobotOptions {
            publish_depth,
            ..SimRobotOptions::default()
        };
        let sim = SimRobotNode::spawn(&session, robot(10.0), options).unwrap();
        let link = ZenohRobotLink::open(&session, LinkOptions::default()).unwrap();
        let mut frame = None;
        assert!(
            wait_until(Duration::from_secs(20), || {
                frame = link.latest_frame().unwrap().filter(|f| f.ground_truth.is_some());
                frame.is_some()
            }),
            "a frame"
        );
        let frame = frame.unwrap();
        let depth_topic = link
            .connection()
            .topics
            .into_iter()
            .find(|t| t.topic == "/camera/depth/image_raw")
            .expect("the depth topic is listed");
        assert!(!depth_topic.required);
        if publish_depth {
            // Standing still at the start: the depth of the frame rendered there.
            let depth = frame.depth.as_ref().expect("the frame's depth");
            assert_eq!(depth.to_millimetres(), expected);
            assert!(depth_topic.messages > 0);
        } else {
            assert!(frame.depth.is_none());
            assert_eq!(depth_topic.messages, 0);
            assert!(
                link.connection().all_fresh(Duration::from_secs(2)),
                "a camera without depth is still connected"
            );
        }
        sim.shutdown().unwrap();
    }
}

#[test]
fn rmw_style_across_sessions_with_attachments_and_liveliness() {
    let (robot_side, server_side) = joined_sessions();
    let style = KeyStyle::RMW;
    let options = SimRobotOptions {
        namespace: "robot1".into(),
        style,
        ..SimRobotOptions::default()
    };
    let sim = SimRobotNode::spawn(&robot_side, robot(10.0), options).unwrap();
    let link = ZenohRobotLink::open(
        &server_side,
        LinkOptions {
            namespace: "robot1".into(),
            style,
            frames: FrameSource::Raw,
            ..LinkOptions::default()
        },
    )
    .unwrap();
    let observer = RosNode::new(&server_side, style, "", "observer").unwrap();
    let (log, _subscription) = record_odometry(&observer, "robot1");
    // A listener in the robot's own session hears every sample: local delivery has no queue to
    // drop from, so there the numbering must be exactly consecutive.
    let local_observer = RosNode::new(&robot_side, style, "", "local_observer").unwrap();
    let (local_log, _local_subscription) = record_odometry(&local_observer, "robot1");
    let frame = link
        .wait_for_frame(0, Duration::from_secs(20))
        .unwrap()
        .expect("a raw frame crosses the sessions");
    assert_eq!(
        (frame.width, frame.height, frame.rgb.len()),
        (64, 48, 64 * 48 * 3)
    );
    let k = frame.intrinsics.expect("camera info of the same size");
    assert!((k.cx - 31.5).abs() < 1e-9 && (k.cy - 23.5).abs() < 1e-9, "{k:?}");
    drive_then_vanish(&link, &log, Duration::from_millis(1000));

    // Every sample has rmw_zenoh's attachment: one GID, increasing sequence numbers, a recent time.
    let expected_key = format!(
        "0/robot1/odom/nav_msgs::msg::dds_::Odometry_/{}",
        mnav_robot::type_hash::rihs01(Odometry::TYPE_NAME).unwrap()
    );
    let attachments_of = |log: &OdometryLog| -> Vec<Attachment> {
        log.lock()
            .unwrap()
            .iter()
            .map(|(_, a, key)| {
                assert_eq!(key, &expected_key);
                a.expect("an attachment on every rmw sample")
            })
            .collect()
    };
    let local = attachments_of(&local_log);
    assert!(local.len() > 10);
    for pair in local.windows(2) {
        assert_eq!(pair[1].sequence_number, pair[0].sequence_number + 1);
        assert_eq!(pair[1].gid, pair[0].gid);
    }
    // Odometry is sent with `CongestionControl::Drop` (as rmw_zenoh does for keep-last QoS), so a
    // loaded link may lose a sample on the way: the far side sees gaps, never repeats or reordering.
    let attachments = attachments_of(&log);
    assert!(attachments.len() > 10);
    for pair in attachments.windows(2) {
        assert!(
            pair[1].sequence_number > pair[0].sequence_number,
            "{} then {}",
            pair[0].sequence_number,
            pair[1].sequence_number
        );
        assert_eq!(pair[1].gid, pair[0].gid);
    }
    assert_eq!(attachments[0].gid, local[0].gid, "both sides hear one publisher");
    let age = mnav_robot::wall_clock_ns() - attachments[attachments.len() - 1].source_timestamp_ns;
    assert!(
        (0..5_000_000_000).contains(&age),
        "source timestamps are wall-clock ns: {age}"
    );

    // The graph, as `ros2 topic list` would see it through liveliness tokens.
    let replies = server_side
        .liveliness()
        .get("@ros2_lv/0/**")
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap();
    let mut entities = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            entities.push(rmw::parse_token(sample.key_expr().as_str()).unwrap());
        }
    }
    let has = |kind, node: &str, topic: Option<&str>, ty: Option<&str>| {
        entities.iter().any(|e| {
            e.kind == kind && e.node == node && e.topic.as_deref() == topic && e.ros_type.as_deref() == ty
        })
    };
    let sim_node = "/robot1/mast3r_nav_sim_robot";
    assert!(has(GraphEntityKind::Node, sim_node, None, None), "{entities:#?}");
    for (topic, ty) in [
        ("/robot1/odom", "nav_msgs/msg/Odometry"),
        ("/robot1/camera/image_raw", "sensor_msgs/msg/Image"),
        (
            "/robot1/camera/image_raw/compressed",
            "sensor_msgs/msg/CompressedImage",
        ),
        ("/robot1/camera/camera_info", "sensor_msgs/msg/CameraInfo"),
    ] {
        assert!(
            has(GraphEntityKind::Publisher, sim_node, Some(topic), Some(ty)),
            "{topic}: {entities:#?}"
        );
    }
    assert!(has(
        GraphEntityKind::Subscription,
        sim_node,
        Some("/robot1/cmd_vel"),
        Some("geometry_msgs/msg/Twist")
    ));
    assert!(has(
        GraphEntityKind::Publisher,
        "/robot1/mast3r_nav",
        Some("/robot1/cmd_vel"),
        Some("geometry_msgs/msg/Twist")
    ));
    assert!(
        link.connection().all_fresh(Duration::from_secs(1)),
        "{:?}",
        link.connection()
    );
    drop(link);
    sim.shutdown().unwrap();
}

#[test]
fn humble_keys_are_heard_by_a_jazzy_link_and_stamped_commands_drive() {
    let session = isolated_session();
    let humble = KeyStyle::Rmw {
        domain: 3,
        hashes: TypeHashMode::NotSupported,
    };
    let options = SimRobotOptions {
        style: humble,
        publish_raw: false,
        ..SimRobotOptions::default()
    };
    let sim = SimRobotNode::spawn(&session, robot(10.0), options).unwrap();
    let link = ZenohRobotLink::open(
        &session,
        LinkOptions {
            style: KeyStyle::Rmw {
                domain: 3,
                hashes: TypeHashMode::Rihs01,
            },
            velocity: mnav_robot::link::VelocityMessage::TwistStamped,
            ..LinkOptions::default()
        },
    )
    .unwrap();
    let observer = RosNode::new(&session, humble, "", "observer").unwrap();
    let (log, _subscription) = record_odometry(&observer, "");
    assert!(link.wait_for_frame(0, Duration::from_secs(20)).unwrap().is_some());
    assert!(
        link.command_key().contains("TwistStamped_/RIHS01_"),
        "{}",
        link.command_key()
    );
    drive_then_vanish(&link, &log, Duration::from_millis(1000));
    assert!(
        log.lock().unwrap()[0]
            .2
            .ends_with("/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported")
    );
    sim.shutdown().unwrap();
}

#[test]
fn a_slow_consumer_gets_the_newest_frame_and_bad_samples_are_counted() {
    let session = isolated_session();
    let sim = SimRobotNode::spawn(&session, robot(20.0), SimRobotOptions::default()).unwrap();
    let link = ZenohRobotLink::open(&session, LinkOptions::default()).unwrap();
    let first = link.wait_for_frame(0, Duration::from_secs(20)).unwrap().unwrap();
    let as_trait: &dyn RobotLink = &link;
    assert!(
        as_trait.latest_frame().unwrap().is_some(),
        "the server holds robots as dyn RobotLink"
    );
    // Busy elsewhere for half a second: about ten frames arrive meanwhile.
    std::thread::sleep(Duration::from_millis(500));
    let newest = link.latest_frame().unwrap().unwrap();
    assert!(
        newest.sequence >= first.sequence + 5,
        "{} then {}",
        first.sequence,
        newest.sequence
    );
    assert!(
        newest.sequence + 1 >= link.frame_sequence(),
        "the newest, not the next in a queue"
    );
    assert!(newest.received_at.elapsed() < Duration::from_millis(200));
    // Asking again without a new frame returns the same decoded frame.
    let again = link.latest_frame().unwrap().unwrap();
    assert!(again.sequence >= newest.sequence);
    let next = link
        .wait_for_frame(again.sequence, Duration::from_secs(5))
        .unwrap()
        .unwrap();
    assert!(next.sequence > again.sequence);

    // Garbage on the odometry topic is counted and dropped; good messages keep coming.
    session.put("odom", vec![0u8, 1, 0, 0, 9]).wait().unwrap();
    assert!(wait_until(Duration::from_secs(5), || {
        link.connection()
            .topics
            .iter()
            .any(|t| t.topic == "/odom" && t.rejected >= 1)
    }));
    let before = link.odometry().unwrap().received_at;
    assert!(wait_until(Duration::from_secs(5), || link
        .odometry()
        .unwrap()
        .received_at
        > before));
    sim.shutdown().unwrap();
}

#[test]
fn the_default_rendezvous_joins_two_sessions_without_a_router() {
    let port = free_port();
    let options = ZenohOptions {
        port,
        ..ZenohOptions::default()
    };
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let (first, first_endpoints) = mnav_robot::open_session(&options).unwrap();
    assert_eq!(
        first_endpoints.listen,
        vec![endpoint.clone()],
        "the first one listens"
    );
    let (second, second_endpoints) = mnav_robot::open_session(&options).unwrap();
    assert_eq!(
        second_endpoints.connect,
        vec![endpoint],
        "the second finds the port taken and connects"
    );
    assert_eq!(second_endpoints.listen, vec!["tcp/127.0.0.1:0".to_string()]);

    let received = Arc::new(Mutex::new(Vec::new()));
    let r = received.clone();
    let topic: keys::TopicName = "/chatter_test".parse().unwrap();
    let ty = MessageType::of::<mnav_robot::msgs::Twist>();
    let listener = RosNode::new(&second, KeyStyle::Bridge, "", "listener").unwrap();
    let _subscription = listener
        .subscribe(&topic, ty, Qos::DEFAULT, move |s| {
            r.lock()
                .unwrap()
                .push(mnav_robot::msgs::Twist::from_cdr(&s.payload).unwrap());
        })
        .unwrap();
    let talker = RosNode::new(&first, KeyStyle::Bridge, "", "talker").unwrap();
    let publisher = talker
        .publisher(&topic, ty, Qos::DEFAULT, mnav_robot::node::Delivery::Urgent)
        .unwrap();
    assert!(publisher.wait_for_subscribers(Duration::from_secs(10)).unwrap());
    let twist = mnav_robot::msgs::Twist::planar(0.25, -0.5);
    assert!(wait_until(Duration::from_secs(10), || {
        publisher.put(&twist).unwrap();
        !received.lock().unwrap().is_empty()
    }));
    assert_eq!(received.lock().unwrap()[0], twist);
}

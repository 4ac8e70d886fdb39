//! `mast3r-nav bench link`: camera frames across processes over zenoh, as the navigation loop gets them.
//!
//! Starts `mast3r-nav sim-robot` (this same binary) as the robot process, publishing JPEG frames in
//! the rmw_zenoh style, drives it in a slow turn so that frames change, and records every frame
//! this process receives. The rmw attachment carries each sample's sequence number and publish
//! time, which give the link latency (publish → receipt, both on this machine's wall clock) and the
//! drops (gaps in the sequence); the header stamp gives the frame's age on receipt (capture →
//! receipt, which adds rendering and JPEG encoding).

use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use mnav_robot::config::ZenohOptions;
use mnav_robot::keys::{KeyStyle, MessageType, RobotTopics};
use mnav_robot::msgs::{CompressedImage, RosMessage, Twist};
use mnav_robot::node::{Delivery, RosNode};
use mnav_robot::rmw::Qos;
use serde_json::json;

use crate::output::print_json_line;

#[derive(Debug, Args)]
pub struct BenchLinkArgs {
    /// Seconds of frames to measure (after the warm-up).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Seconds of frames to discard first.
    #[arg(long, default_value_t = 1.0)]
    warmup: f64,
    /// Camera frame rate of the robot process.
    #[arg(long, default_value_t = 30.0)]
    rate: f32,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// JPEG quality (1-100).
    #[arg(long, default_value_t = 80)]
    jpeg_quality: u8,
    /// Scene the robot process renders.
    #[arg(long, default_value = "procedural:0:small")]
    scene: String,
    /// Print one JSON line with the figures as the last line.
    #[arg(long)]
    json: bool,
}

/// One received frame.
#[derive(Debug, Clone, Copy)]
struct Arrival {
    sequence: i64,
    /// Receipt minus publish time (ns, wall clock).
    link_ns: i64,
    /// Receipt minus the frame's header stamp (ns).
    age_ns: i64,
    bytes: usize,
}

/// Kills the robot process however the benchmark ends.
struct RobotProcess(Child);

impl Drop for RobotProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> Result<u16> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(listener.local_addr()?.port())
}

/// The `q`-quantile (0..=1) of sorted values, nearest rank.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

pub fn link(args: BenchLinkArgs) -> Result<()> {
    if !(args.seconds > 0.0 && args.warmup >= 0.0) {
        bail!("--seconds must be positive and --warmup not negative");
    }
    let port = free_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let exe = std::env::current_exe().context("locating this executable")?;
    let child = Command::new(&exe)
        .args(["sim-robot", "--scene", &args.scene, "--style", "rmw", "--no-raw"])
        .args(["--rate", &args.rate.to_string()])
        .args([
            "--width",
            &args.width.to_string(),
            "--height",
            &args.height.to_string(),
        ])
        .args(["--jpeg-quality", &args.jpeg_quality.to_string()])
        .args(["--listen", &endpoint])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {} sim-robot", exe.display()))?;
    let mut robot = RobotProcess(child);
    // Connect once the robot process listens, so that the session meets it at once.
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if let Some(status) = robot.0.try_wait()? {
            bail!("sim-robot exited before it listened: {status}");
        }
        if started.elapsed() > Duration::from_secs(60) {
            bail!("sim-robot did not listen on {endpoint} within 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }

    let (session, _) = mnav_robot::open_session(&ZenohOptions::connecting(endpoint.clone()))?;
    let style = KeyStyle::RMW;
    let topics = RobotTopics::new("")?;
    let node = RosNode::new(&session, style, "", "mast3r_nav_bench")?;
    let arrivals: Arc<Mutex<Vec<Arrival>>> = Arc::default();
    let recording = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (a, rec) = (arrivals.clone(), recording.clone());
    let _frames = node.subscribe(
        &topics.image_compressed,
        MessageType::of::<CompressedImage>(),
        Qos::SENSOR_DATA,
        move |r| {
            let now = mnav_robot::wall_clock_ns();
            let Some(Ok(attachment)) = r.attachment else {
                return;
            };
            let Ok(image) = CompressedImage::from_cdr(&r.payload) else {
                return;
            };
            if rec.load(std::sync::atomic::Ordering::Relaxed) {
                a.lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .push(Arrival {
                        sequence: attachment.sequence_number,
                        link_ns: now - attachment.source_timestamp_ns,
                        age_ns: now - image.header.stamp.as_nanoseconds(),
                        bytes: image.data.len(),
                    });
            }
        },
    )?;
    let command = node.publisher(
        &topics.cmd_vel,
        MessageType::of::<Twist>(),
        Qos::DEFAULT,
        Delivery::Urgent,
    )?;

    // The robot process needs a moment to build its scene and declare its topics.
    let started = Instant::now();
    while !command.has_subscribers()? {
        if let Some(status) = robot.0.try_wait()? {
            bail!("sim-robot exited before it was ready: {status}");
        }
        if started.elapsed() > Duration::from_secs(60) {
            bail!("sim-robot did not come up on {endpoint} within 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let turn = Twist::planar(0.0, 0.4);
    let drive_for = |seconds: f64| -> Result<()> {
        let until = Instant::now() + Duration::from_secs_f64(seconds);
        while Instant::now() < until {
            command.put(&turn)?;
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(())
    };
    drive_for(args.warmup)?;
    recording.store(true, std::sync::atomic::Ordering::Relaxed);
    let measure_start = Instant::now();
    drive_for(args.seconds)?;
    recording.store(false, std::sync::atomic::Ordering::Relaxed);
    let measured = measure_start.elapsed().as_secs_f64();
    command.put(&Twist::default())?;
    drop(robot);

    let arrivals = arrivals
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .clone();
    if arrivals.len() < 2 {
        bail!("only {} frames arrived in {measured:.1} s", arrivals.len());
    }
    let first = arrivals.iter().map(|a| a.sequence).min().unwrap_or(0);
    let last = arrivals.iter().map(|a| a.sequence).max().unwrap_or(0);
    let published = (last - first + 1) as usize;
    let mut sequences: Vec<i64> = arrivals.iter().map(|a| a.sequence).collect();
    sequences.sort_unstable();
    sequences.dedup();
    let dropped = published - sequences.len();
    let out_of_order = arrivals
        .windows(2)
        .filter(|w| w[1].sequence < w[0].sequence)
        .count();
    let ms = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v
    };
    let link_ms = ms(arrivals.iter().map(|a| a.link_ns as f64 * 1e-6).collect());
    let age_ms = ms(arrivals.iter().map(|a| a.age_ns as f64 * 1e-6).collect());
    let mean_bytes = arrivals.iter().map(|a| a.bytes).sum::<usize>() as f64 / arrivals.len() as f64;
    let received_hz = arrivals.len() as f64 / measured;
    let report = json!({
        "width": args.width,
        "height": args.height,
        "target_hz": args.rate,
        "seconds": measured,
        "received": arrivals.len(),
        "published": published,
        "dropped": dropped,
        "out_of_order": out_of_order,
        "received_hz": received_hz,
        "jpeg_bytes_mean": mean_bytes,
        "latency_ms": {"p50": quantile(&link_ms, 0.5), "p99": quantile(&link_ms, 0.99),
                       "max": quantile(&link_ms, 1.0)},
        "frame_age_ms": {"p50": quantile(&age_ms, 0.5), "p99": quantile(&age_ms, 0.99),
                         "max": quantile(&age_ms, 1.0)},
        "key": mnav_robot::keys::publication_key(style, &topics.image_compressed,
                                                  MessageType::of::<CompressedImage>()),
    });
    println!(
        "link: {}x{} JPEG ({:.1} KB) at {:.1} of {} Hz across processes: latency p50 {:.2} ms, p99 {:.2} ms \
         (max {:.2}); frame age p50 {:.2} ms, p99 {:.2} ms; {} of {} frames dropped, {} out of order",
        args.width,
        args.height,
        mean_bytes / 1024.0,
        received_hz,
        args.rate,
        quantile(&link_ms, 0.5),
        quantile(&link_ms, 0.99),
        quantile(&link_ms, 1.0),
        quantile(&age_ms, 0.5),
        quantile(&age_ms, 0.99),
        dropped,
        published,
        out_of_order
    );
    if args.json {
        print_json_line(&report)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
        assert!(quantile(&[], 0.5).is_nan());
    }
}

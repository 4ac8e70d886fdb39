//! The simulated robot in real time: one step per camera frame at a fixed rate, driven by velocity
//! commands as a real robot is (m/s and rad/s, ROS conventions), with a command watchdog.
//!
//! Time is passed in by the caller (seconds on any monotonic clock), so the same code serves the
//! dashboard's live robot, a zenoh robot node and deterministic tests. Each frame applies the latest
//! command scaled to one frame period, within the robot's per-step limits; a command older than the
//! watchdog timeout is treated as zero, so a robot whose operator vanished stops by itself. Frames
//! that fell due while nobody asked are not queued: [`RealTimeRobot::advance`] catches the robot's
//! motion up step by step but renders only the newest frame.

use crate::render::{CameraSpec, Frame, FrameRenderer, Pose2, Renderer};
use crate::robot::{RobotSpec, StepOutcome};
use crate::scene::Scene;

/// Rate and safety settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealTimeConfig {
    /// Camera frames (and simulation steps) per second.
    pub rate_hz: f32,
    /// A command older than this is treated as zero velocity (seconds).
    pub command_timeout: f32,
    /// Largest speed and turn rate accepted (m/s, rad/s); the per-step limits of the robot also apply.
    pub max_linear_speed: f32,
    pub max_angular_speed: f32,
}

impl Default for RealTimeConfig {
    fn default() -> Self {
        Self {
            rate_hz: 10.0,
            command_timeout: 0.25,
            max_linear_speed: 0.5,
            max_angular_speed: 1.0,
        }
    }
}

/// A velocity command and when it arrived.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Command {
    linear: f32,
    angular: f32,
    at: f64,
}

/// What the robot reports after a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// Frame number since start (counts skipped frames too).
    pub sequence: u64,
    /// Time the frame is stamped with.
    pub stamp: f64,
    pub pose: Pose2,
    /// Velocity actually achieved over the last step (m/s, rad/s).
    pub linear_velocity: f32,
    pub angular_velocity: f32,
    pub collided: bool,
    /// Steps simulated since the previous tick (more than one when the caller fell behind).
    pub steps: u32,
}

/// A simulated robot advancing in real time.
#[derive(Debug)]
pub struct RealTimeRobot {
    scene: Scene,
    robot: RobotSpec,
    camera: CameraSpec,
    config: RealTimeConfig,
    pose: Pose2,
    command: Option<Command>,
    started: f64,
    steps_done: u64,
    renderer: Box<dyn FrameRenderer>,
    frame: Frame,
}

impl RealTimeRobot {
    /// A robot at `start`, whose clock starts at `now`.
    pub fn new(
        scene: Scene,
        robot: RobotSpec,
        camera: CameraSpec,
        config: RealTimeConfig,
        start: Pose2,
        now: f64,
    ) -> Self {
        Self {
            scene,
            robot,
            camera,
            config,
            pose: start,
            command: None,
            started: now,
            steps_done: 0,
            renderer: Box::new(Renderer::new()),
            frame: Frame::default(),
        }
    }

    /// Draws the camera frames with `renderer` (made for this robot's scene) instead of the CPU
    /// ray caster.
    pub fn with_renderer(mut self, renderer: Box<dyn FrameRenderer>) -> Self {
        self.renderer = renderer;
        self
    }

    /// `cpu` or `gpu`: where the camera frames are drawn.
    pub fn render_backend(&self) -> &'static str {
        self.renderer.backend()
    }

    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    pub fn config(&self) -> &RealTimeConfig {
        &self.config
    }

    /// The newest rendered frame.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }

    /// Sets the velocity command (m/s forward, rad/s with positive = left), received at `now`.
    /// Non-finite values are treated as zero.
    pub fn command(&mut self, linear: f32, angular: f32, now: f64) {
        let clean = |v: f32, max: f32| if v.is_finite() { v.clamp(-max, max) } else { 0.0 };
        self.command = Some(Command {
            linear: clean(linear, self.config.max_linear_speed),
            angular: clean(angular, self.config.max_angular_speed),
            at: now,
        });
    }

    /// Stops at once (an e-stop or a lost link): the command becomes zero.
    pub fn stop(&mut self, now: f64) {
        self.command(0.0, 0.0, now);
    }

    /// Moves the robot onto a new clock whose time is now `now`: the next frame falls due a period
    /// later, and the previous command (stamped on the old clock) is forgotten.
    pub fn restart_clock(&mut self, now: f64) {
        self.started = now;
        self.steps_done = 0;
        self.command = None;
    }

    /// Seconds between frames.
    pub fn period(&self) -> f64 {
        1.0 / f64::from(self.config.rate_hz.max(1e-3))
    }

    /// Time the next frame falls due.
    pub fn next_frame_at(&self) -> f64 {
        self.started + (self.steps_done + 1) as f64 * self.period()
    }

    /// Simulates every step due by `now` and renders the newest frame; `None` when no frame is due.
    pub fn advance(&mut self, now: f64) -> Option<Tick> {
        let period = self.period();
        // A hair of slack so that a frame asked for exactly on time is not lost to rounding.
        let due = ((now - self.started) / period + 1e-6).floor().max(0.0) as u64;
        if due <= self.steps_done {
            return None;
        }
        let mut last = StepOutcome {
            moved: 0.0,
            collided: false,
        };
        let mut last_turn = 0.0;
        let steps = due - self.steps_done;
        for k in 0..steps {
            let stamp = self.started + (self.steps_done + k + 1) as f64 * period;
            let (linear, angular) = match self.command {
                Some(c) if stamp - c.at <= f64::from(self.config.command_timeout) => (c.linear, c.angular),
                _ => (0.0, 0.0),
            };
            let dt = period as f32;
            let yaw_before = self.pose.yaw;
            last = self
                .robot
                .step(&self.scene, &mut self.pose, linear * dt, angular * dt);
            last_turn = crate::robot::wrap_angle(yaw_before - self.pose.yaw);
            if linear < 0.0 {
                last.moved = -last.moved;
            }
        }
        self.steps_done = due;
        self.renderer
            .render_frame(&self.scene, &self.camera, &self.pose, &mut self.frame);
        Some(Tick {
            sequence: due,
            stamp: self.started + due as f64 * period,
            pose: self.pose,
            linear_velocity: last.moved / period as f32,
            angular_velocity: last_turn / period as f32,
            collided: last.collided,
            steps: steps.min(u64::from(u32::MAX)) as u32,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::{HouseSize, procedural_house};

    fn robot_in_room() -> RealTimeRobot {
        let scene = procedural_house(4, HouseSize::Small);
        let robot = RobotSpec::default();
        let start = crate::route::free_point_near(&scene, &robot, scene.rooms[0].rect.centre()).unwrap();
        let camera = CameraSpec {
            width: 32,
            height: 24,
            ..CameraSpec::default()
        };
        RealTimeRobot::new(
            scene,
            robot,
            camera,
            RealTimeConfig::default(),
            Pose2 {
                x: start[0],
                z: start[1],
                yaw: 0.0,
            },
            100.0,
        )
    }

    #[test]
    fn frames_come_at_the_rate_and_commands_move_the_robot() {
        let mut r = robot_in_room();
        assert!(r.advance(100.05).is_none(), "no frame before the first period");
        let tick = r.advance(100.1).unwrap();
        assert_eq!((tick.sequence, tick.steps), (1, 1));
        assert!(r.advance(100.15).is_none());
        // Turn left at 0.5 rad/s: yaw falls by 0.05 rad per 0.1 s frame (this crate's yaw convention).
        let yaw = r.pose().yaw;
        r.command(0.0, 0.5, 100.15);
        let tick = r.advance(100.2).unwrap();
        assert!((crate::robot::wrap_angle(yaw - tick.pose.yaw) - 0.05).abs() < 1e-4);
        assert!((tick.angular_velocity - 0.5).abs() < 1e-3);
        assert_eq!(r.frame().depth.len(), 32 * 24);
    }

    #[test]
    fn a_restarted_clock_starts_over() {
        let mut r = robot_in_room();
        r.command(0.3, 0.0, 100.0);
        r.advance(100.3);
        let pose = r.pose();
        r.restart_clock(0.0);
        assert!(
            r.advance(0.05).is_none(),
            "nothing is due before a period on the new clock"
        );
        let tick = r.advance(0.1).unwrap();
        assert_eq!((tick.sequence, tick.stamp), (1, 0.1));
        assert_eq!(tick.pose, pose, "the old command is gone");
    }

    #[test]
    fn the_watchdog_stops_a_robot_without_commands() {
        let mut r = robot_in_room();
        let start = r.pose();
        r.command(0.3, 0.0, 100.0);
        r.advance(100.1);
        let moving = r.pose();
        assert!(
            (moving.x - start.x).hypot(moving.z - start.z) > 0.02,
            "the command moved the robot"
        );
        // No command for more than 0.25 s: no further motion.
        r.advance(100.5);
        let stopped = r.pose();
        r.advance(101.0);
        assert_eq!(r.pose(), stopped);
        let tick = r.advance(101.1).unwrap();
        assert_eq!(tick.linear_velocity, 0.0);
    }

    #[test]
    fn a_late_caller_gets_the_newest_frame_not_a_queue() {
        let mut r = robot_in_room();
        r.command(0.2, 0.0, 100.0);
        let tick = r.advance(100.2 + 1e-9).unwrap();
        assert_eq!((tick.sequence, tick.steps), (2, 2));
        assert!(r.advance(100.25).is_none());
        // Non-finite commands are zero, and speeds are clamped to the configured maxima.
        r.command(f32::NAN, 100.0, 100.25);
        let yaw = r.pose().yaw;
        r.advance(100.3 + 1e-9);
        let turned = crate::robot::wrap_angle(yaw - r.pose().yaw);
        assert!(
            turned <= 0.1 + 1e-6 && turned > 0.0,
            "turn clamped to 1 rad/s: {turned}"
        );
    }

    /// Counts its frames and draws them with the CPU ray caster.
    #[derive(Debug, Default)]
    struct CountingRenderer {
        frames: std::sync::Arc<std::sync::atomic::AtomicUsize>,
        cpu: Renderer,
    }

    impl FrameRenderer for CountingRenderer {
        fn render_frame(&mut self, scene: &Scene, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame) {
            self.frames.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            self.cpu.render(scene, camera, pose, frame);
        }

        fn backend(&self) -> &'static str {
            "gpu"
        }
    }

    #[test]
    fn frames_are_drawn_by_the_renderer_given() {
        let plain = robot_in_room();
        assert_eq!(plain.render_backend(), "cpu");
        let renderer = CountingRenderer::default();
        let frames = renderer.frames.clone();
        let mut r = robot_in_room().with_renderer(Box::new(renderer));
        assert_eq!(r.render_backend(), "gpu");
        r.advance(100.2 + 1e-9).unwrap();
        assert_eq!(frames.load(std::sync::atomic::Ordering::SeqCst), 1);
        let mut want = Frame::default();
        Renderer::new().render(r.scene(), r.camera(), &r.pose(), &mut want);
        assert_eq!(r.frame(), &want);
    }
}

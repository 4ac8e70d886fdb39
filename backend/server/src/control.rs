//! Who moves the robot: teleop, autonomy, the emergency stop, the control lease and the watchdog.
//!
//! One task sends the robot a command every [`TICK`]: the e-stop's zero while it is latched, else
//! the newest teleop command if it is fresh (teleop overrides autonomy), else the navigation loop's
//! if fresh, else zero. A teleop command is fresh for [`TELEOP_TIMEOUT`], an autonomy command (one
//! per camera frame) for [`AUTONOMY_TIMEOUT`], so when commands stop (browser gone, link lost, loop
//! stalled) the robot is sent zero within `timeout + TICK` ≤ 240 ms.
//! After [`IDLE_STOPS`] zeros the task goes quiet, so other tools may drive an idle robot.
//!
//! One operator holds the control lease; others watch. Operators are sessions the server opens
//! ([`Control::open_session`]): an unguessable id bound to one WebSocket connection, and a name
//! others see. The lease is taken by the first control action when free (or on request), renewed
//! by each control action — never by merely being connected — and lapses after the settings'
//! `lease_timeout_seconds` without input, so an idle tab does not keep control. Another operator may
//! request control: the holder is asked, and the request is granted when the holder agrees, or when
//! the holder has not answered within [`REQUEST_TIMEOUT`]. Anyone may engage the e-stop; releasing
//! it takes the lease.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mnav_protocol::api::{ControlMode, ControlRequest, ControlStatus, Velocity};
use mnav_robot::link::{RobotLink, VelocityCommand};

/// The command period.
pub const TICK: Duration = Duration::from_millis(40);
/// How long a teleop command stays in force (browsers send them at 20 Hz).
pub const TELEOP_TIMEOUT: Duration = Duration::from_millis(150);
/// How long a navigation command stays in force (one per camera frame, 10 Hz).
pub const AUTONOMY_TIMEOUT: Duration = Duration::from_millis(200);
/// Zero commands sent after activity ends before the task goes quiet.
pub const IDLE_STOPS: u32 = 10;
/// A lease lapses after this long without its holder's input, unless the settings say otherwise.
pub const LEASE_TIMEOUT: Duration = Duration::from_secs(30);
/// A request for control that the holder leaves unanswered this long is granted.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);
/// Open operator sessions at most (WebSocket connections and the anonymous REST operator).
pub const MAX_SESSIONS: usize = 256;
/// The operator of REST calls that name none (`X-Client-Id` absent).
pub const ANONYMOUS: &str = "api";

/// Why a control action was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    #[error("operator {holder:?} holds the control lease; watch, or ask them to release it")]
    LeaseHeld { holder: String },
    #[error("the emergency stop is engaged; release it first")]
    Estopped,
    #[error("{0}")]
    Invalid(String),
    #[error("unknown operator id: ids are issued by the server (the WebSocket's hello message)")]
    UnknownClient,
    #[error("too many operator sessions open ({MAX_SESSIONS}); close some dashboards")]
    TooManySessions,
    #[error("no request for control is waiting for you")]
    NoRequest,
}

#[derive(Debug)]
struct Lease {
    holder: String,
    renewed: Instant,
}

#[derive(Debug)]
struct Request {
    from: String,
    at: Instant,
}

/// An operator session: its id is a secret of its connection; its name is what others see.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Session {
    pub id: String,
    pub name: String,
}

#[derive(Debug)]
struct State {
    estop: bool,
    teleop: Option<(VelocityCommand, Instant)>,
    autonomy: Option<(VelocityCommand, Instant)>,
    lease: Option<Lease>,
    request: Option<Request>,
    /// Open sessions: id → name.
    sessions: std::collections::HashMap<String, String>,
    lease_timeout: Duration,
    mode: ControlMode,
    last_sent: VelocityCommand,
    commands_sent: u64,
    /// Zeros sent since the last active command.
    idle_stops: u32,
}

/// The arbiter. Cheap to share (`Arc`).
#[derive(Debug)]
pub struct Control {
    state: Mutex<State>,
    /// Speed limits applied to every command (m/s, rad/s).
    limits: Mutex<(f64, f64)>,
}

impl Control {
    pub fn new(max_linear: f64, max_angular: f64) -> Self {
        Self {
            state: Mutex::new(State {
                estop: false,
                teleop: None,
                autonomy: None,
                lease: None,
                request: None,
                sessions: std::collections::HashMap::from([(ANONYMOUS.to_string(), ANONYMOUS.to_string())]),
                lease_timeout: LEASE_TIMEOUT,
                mode: ControlMode::Idle,
                last_sent: VelocityCommand::STOP,
                commands_sent: 0,
                idle_stops: IDLE_STOPS,
            }),
            limits: Mutex::new((max_linear, max_angular)),
        }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn set_limits(&self, max_linear: f64, max_angular: f64) {
        *self.limits.lock().unwrap_or_else(|p| p.into_inner()) = (max_linear, max_angular);
    }

    fn clamp(&self, v: Velocity) -> Result<VelocityCommand, ControlError> {
        if !v.linear.is_finite() || !v.angular.is_finite() {
            return Err(ControlError::Invalid(format!(
                "velocity must be finite numbers, got linear {} angular {}",
                v.linear, v.angular
            )));
        }
        let (l, a) = *self.limits.lock().unwrap_or_else(|p| p.into_inner());
        Ok(VelocityCommand {
            linear: v.linear.clamp(-l, l),
            angular: v.angular.clamp(-a, a),
        })
    }

    /// How long a lease lasts without input (the settings' `lease_timeout_seconds`).
    pub fn set_lease_timeout(&self, timeout: Duration) {
        self.state().lease_timeout = timeout;
    }

    /// Opens an operator session named `name`, with a fresh unguessable id.
    pub fn open_session(&self, name: &str) -> Result<Session, ControlError> {
        let id = random_id().map_err(|e| ControlError::Invalid(format!("no session id: {e}")))?;
        let mut state = self.state();
        if state.sessions.len() >= MAX_SESSIONS {
            return Err(ControlError::TooManySessions);
        }
        state.sessions.insert(id.clone(), name.to_string());
        Ok(Session {
            id,
            name: name.to_string(),
        })
    }

    /// Closes a session: its lease and its request end with it.
    pub fn close_session(&self, id: &str) {
        let mut state = self.state();
        if id != ANONYMOUS {
            state.sessions.remove(id);
        }
        if state.lease.as_ref().is_some_and(|l| l.holder == id) {
            state.lease = None;
        }
        if state.request.as_ref().is_some_and(|r| r.from == id) {
            state.request = None;
        }
    }

    /// The name of session `id` (what events and other operators see).
    pub fn name_of(&self, id: &str) -> String {
        self.state()
            .sessions
            .get(id)
            .cloned()
            .unwrap_or_else(|| "?".into())
    }

    /// Whether `id` is an open session (REST calls may act as one).
    pub fn known(&self, id: &str) -> bool {
        self.state().sessions.contains_key(id)
    }

    /// Checks (and takes or renews) the lease for `client`.
    pub fn authorize(&self, client: &str, now: Instant) -> Result<(), ControlError> {
        let mut state = self.state();
        Self::authorize_locked(&mut state, client, now)
    }

    fn authorize_locked(state: &mut State, client: &str, now: Instant) -> Result<(), ControlError> {
        if !state.sessions.contains_key(client) {
            return Err(ControlError::UnknownClient);
        }
        Self::settle_request(state, now);
        let timeout = state.lease_timeout;
        match &mut state.lease {
            Some(lease) if lease.holder == client => {
                lease.renewed = now;
                Ok(())
            }
            Some(lease) if now.duration_since(lease.renewed) < timeout => Err(ControlError::LeaseHeld {
                holder: state.sessions.get(&lease.holder).cloned().unwrap_or_default(),
            }),
            _ => {
                state.lease = Some(Lease {
                    holder: client.to_string(),
                    renewed: now,
                });
                if state.request.as_ref().is_some_and(|r| r.from == client) {
                    state.request = None;
                }
                Ok(())
            }
        }
    }

    /// Grants a request the holder left unanswered for [`REQUEST_TIMEOUT`].
    fn settle_request(state: &mut State, now: Instant) {
        if let Some(request) = &state.request
            && now.duration_since(request.at) >= REQUEST_TIMEOUT
        {
            state.lease = Some(Lease {
                holder: request.from.clone(),
                renewed: now,
            });
            state.request = None;
        }
    }

    /// `client` asks for control: taken at once when free, else the holder is asked.
    pub fn request(&self, client: &str, now: Instant) -> Result<(), ControlError> {
        let mut state = self.state();
        match Self::authorize_locked(&mut state, client, now) {
            Err(ControlError::LeaseHeld { .. }) => {
                if state.request.as_ref().is_none_or(|r| r.from != client) {
                    state.request = Some(Request {
                        from: client.to_string(),
                        at: now,
                    });
                }
                Ok(())
            }
            other => other,
        }
    }

    /// The holder's answer to the waiting request.
    pub fn answer(&self, client: &str, grant: bool, now: Instant) -> Result<(), ControlError> {
        let mut state = self.state();
        Self::settle_request(&mut state, now);
        let holds = state.lease.as_ref().is_some_and(|l| l.holder == client);
        let Some(request) = state.request.take_if(|_| holds) else {
            return Err(ControlError::NoRequest);
        };
        if grant {
            state.lease = Some(Lease {
                holder: request.from,
                renewed: now,
            });
        }
        Ok(())
    }

    /// Gives the lease up if `client` holds it (and withdraws its request).
    pub fn release(&self, client: &str) {
        let mut state = self.state();
        if state.lease.as_ref().is_some_and(|l| l.holder == client) {
            state.lease = None;
            // A waiting request gets the lease that is now free.
            if let Some(request) = state.request.take() {
                state.lease = Some(Lease {
                    holder: request.from,
                    renewed: Instant::now(),
                });
            }
        }
        if state.request.as_ref().is_some_and(|r| r.from == client) {
            state.request = None;
        }
    }

    /// What `client` sees of itself.
    pub fn view(&self, client: &str, now: Instant) -> (bool, bool) {
        let mut state = self.state();
        Self::settle_request(&mut state, now);
        let timeout = state.lease_timeout;
        let holds = state
            .lease
            .as_ref()
            .is_some_and(|l| l.holder == client && now.duration_since(l.renewed) < timeout);
        let asked = holds && state.request.is_some();
        (holds, asked)
    }

    /// A teleop command from `client`.
    pub fn teleop(&self, client: &str, v: Velocity, now: Instant) -> Result<(), ControlError> {
        let command = self.clamp(v)?;
        let mut state = self.state();
        Self::authorize_locked(&mut state, client, now)?;
        if state.estop {
            return Err(ControlError::Estopped);
        }
        state.teleop = Some((command, now));
        Ok(())
    }

    /// A command from the navigation loop (used only while no teleop is in force).
    pub fn autonomy(&self, v: Velocity, now: Instant) -> Result<(), ControlError> {
        let command = self.clamp(v)?;
        self.state().autonomy = Some((command, now));
        Ok(())
    }

    /// Drops the navigation loop's command at once (navigation paused or stopped).
    pub fn clear_autonomy(&self) {
        self.state().autonomy = None;
    }

    /// Engages (anyone) or releases (the lease holder) the e-stop.
    pub fn estop(&self, client: &str, engaged: bool, now: Instant) -> Result<(), ControlError> {
        let mut state = self.state();
        if engaged {
            state.estop = true;
            state.teleop = None;
            state.autonomy = None;
        } else {
            Self::authorize_locked(&mut state, client, now)?;
            state.estop = false;
        }
        Ok(())
    }

    pub fn estopped(&self) -> bool {
        self.state().estop
    }

    /// Whether teleop is in force (navigation waits while an operator drives).
    pub fn teleop_active(&self, now: Instant) -> bool {
        self.state()
            .teleop
            .is_some_and(|(_, at)| now.duration_since(at) < TELEOP_TIMEOUT)
    }

    /// The command to send at `now`, or `None` to stay quiet. Pure bookkeeping, no I/O.
    pub fn decide(&self, now: Instant) -> Option<VelocityCommand> {
        let mut state = self.state();
        let fresh = |c: Option<(VelocityCommand, Instant)>, timeout: Duration| {
            c.filter(|(_, at)| now.duration_since(*at) < timeout)
                .map(|(v, _)| v)
        };
        let (mode, command) = if state.estop {
            (ControlMode::Estop, Some(VelocityCommand::STOP))
        } else if let Some(v) = fresh(state.teleop, TELEOP_TIMEOUT) {
            (ControlMode::Teleop, Some(v))
        } else if let Some(v) = fresh(state.autonomy, AUTONOMY_TIMEOUT) {
            (ControlMode::Autonomy, Some(v))
        } else {
            (ControlMode::Idle, None)
        };
        state.mode = mode;
        let command = match command {
            Some(v) => {
                state.idle_stops = 0;
                v
            }
            None if state.idle_stops < IDLE_STOPS => {
                state.idle_stops += 1;
                VelocityCommand::STOP
            }
            None => return None,
        };
        state.last_sent = command;
        state.commands_sent += 1;
        Some(command)
    }

    pub fn status(&self, now: Instant) -> ControlStatus {
        let mut state = self.state();
        Self::settle_request(&mut state, now);
        let timeout = state.lease_timeout;
        let lease = state
            .lease
            .as_ref()
            .filter(|l| now.duration_since(l.renewed) < timeout);
        let name = |id: &str| state.sessions.get(id).cloned().unwrap_or_default();
        ControlStatus {
            mode: state.mode,
            estop: state.estop,
            lease_holder: lease.map(|l| name(&l.holder)),
            lease_idle_seconds: lease.map(|l| now.duration_since(l.renewed).as_secs_f64()),
            lease_timeout_seconds: timeout.as_secs_f64(),
            request: state.request.as_ref().map(|r| ControlRequest {
                from: name(&r.from),
                seconds_left: REQUEST_TIMEOUT
                    .saturating_sub(now.duration_since(r.at))
                    .as_secs_f64(),
            }),
            command: Velocity {
                linear: state.last_sent.linear,
                angular: state.last_sent.angular,
            },
            commands_sent: state.commands_sent,
        }
    }

    /// Sends [`Self::decide`]'s commands every [`TICK`] until `shutdown` fires; then a last zero.
    pub async fn run(
        self: Arc<Self>,
        link: Arc<dyn RobotLink>,
        mut shutdown: tokio::sync::watch::Receiver<bool>,
    ) {
        let mut ticker = tokio::time::interval(TICK);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = ticker.tick() => {}
                _ = shutdown.changed() => break,
            }
            if let Some(command) = self.decide(Instant::now())
                && let Err(e) = link.send_velocity(command)
            {
                tracing::warn!("sending a velocity command: {e}");
            }
        }
        if let Err(e) = link.send_velocity(VelocityCommand::STOP) {
            tracing::warn!("sending the final stop: {e}");
        }
    }
}

/// 128 random bits as hex, from the kernel.
pub fn random_id() -> std::io::Result<String> {
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom").and_then(|mut f| std::io::Read::read_exact(&mut f, &mut bytes))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A control with open sessions named `names` (their ids are their names, for readable tests).
    fn with_sessions(names: &[&str]) -> Control {
        let c = Control::new(0.5, 1.0);
        for n in names {
            c.state().sessions.insert(n.to_string(), n.to_string());
        }
        c
    }

    fn v(linear: f64, angular: f64) -> Velocity {
        Velocity { linear, angular }
    }

    #[test]
    fn teleop_overrides_autonomy_and_expires() {
        let c = with_sessions(&["a", "b"]);
        let t0 = Instant::now();
        c.autonomy(v(0.2, 0.0), t0).unwrap();
        c.teleop("a", v(0.1, 0.3), t0).unwrap();
        assert_eq!(c.decide(t0).unwrap().angular, 0.3);
        assert_eq!(c.status(t0).mode, ControlMode::Teleop);
        // Teleop and autonomy both stale: zero.
        let later = t0 + AUTONOMY_TIMEOUT;
        assert_eq!(c.decide(later), Some(VelocityCommand::STOP));
        c.autonomy(v(0.2, 0.0), later).unwrap();
        assert_eq!(c.decide(later).unwrap().linear, 0.2);
        assert_eq!(c.status(later).mode, ControlMode::Autonomy);
    }

    #[test]
    fn idle_sends_a_few_zeros_then_goes_quiet() {
        let c = with_sessions(&["a", "b"]);
        let t0 = Instant::now();
        // Fresh server: quiet.
        assert_eq!(c.decide(t0), None);
        c.teleop("a", v(0.3, 0.0), t0).unwrap();
        assert!(c.decide(t0).is_some());
        let late = t0 + TELEOP_TIMEOUT;
        for _ in 0..IDLE_STOPS {
            assert_eq!(c.decide(late), Some(VelocityCommand::STOP));
        }
        assert_eq!(c.decide(late), None);
    }

    #[test]
    fn commands_are_clamped_and_must_be_finite() {
        let c = with_sessions(&["a", "b"]);
        let t0 = Instant::now();
        c.teleop("a", v(3.0, -9.0), t0).unwrap();
        let sent = c.decide(t0).unwrap();
        assert_eq!((sent.linear, sent.angular), (0.5, -1.0));
        assert!(matches!(
            c.teleop("a", v(f64::NAN, 0.0), t0),
            Err(ControlError::Invalid(_))
        ));
    }

    #[test]
    fn estop_latches_until_the_holder_releases_it() {
        let c = with_sessions(&["a", "b"]);
        let t0 = Instant::now();
        c.teleop("a", v(0.3, 0.0), t0).unwrap();
        c.estop("b", true, t0).unwrap();
        assert_eq!(c.teleop("a", v(0.3, 0.0), t0), Err(ControlError::Estopped));
        for k in 0..50 {
            assert_eq!(c.decide(t0 + TICK * k), Some(VelocityCommand::STOP), "latched");
        }
        assert!(matches!(
            c.estop("b", false, t0),
            Err(ControlError::LeaseHeld { .. })
        ));
        c.estop("a", false, t0).unwrap();
        c.teleop("a", v(0.3, 0.0), t0).unwrap();
        assert_eq!(c.decide(t0).unwrap().linear, 0.3);
    }

    #[test]
    fn one_lease_holder_at_a_time_until_it_lapses_without_input() {
        let c = with_sessions(&["a", "b"]);
        let t0 = Instant::now();
        c.teleop("a", v(0.1, 0.0), t0).unwrap();
        assert_eq!(
            c.teleop("b", v(0.1, 0.0), t0),
            Err(ControlError::LeaseHeld { holder: "a".into() })
        );
        // Being connected (watching the state) does not renew it: only input does.
        assert_eq!(c.view("a", t0 + LEASE_TIMEOUT / 2), (true, false));
        assert!(c.authorize("b", t0 + LEASE_TIMEOUT / 2).is_err(), "still held");
        c.teleop("a", v(0.1, 0.0), t0 + LEASE_TIMEOUT / 2).unwrap();
        assert!(c.authorize("b", t0 + LEASE_TIMEOUT).is_err(), "renewed by input");
        assert!(c.authorize("b", t0 + LEASE_TIMEOUT * 2).is_ok(), "lapsed");
        assert_eq!(
            c.status(t0 + LEASE_TIMEOUT * 2).lease_holder.as_deref(),
            Some("b")
        );
        c.release("b");
        assert!(c.authorize("a", t0 + LEASE_TIMEOUT * 2).is_ok());
        // The timeout is a setting.
        c.set_lease_timeout(Duration::from_secs(2));
        let t1 = t0 + LEASE_TIMEOUT * 2;
        assert!(c.authorize("b", t1 + Duration::from_secs(1)).is_err());
        assert!(c.authorize("b", t1 + Duration::from_secs(3)).is_ok());
    }

    #[test]
    fn only_sessions_the_server_opened_may_act() {
        let c = Control::new(0.5, 1.0);
        let t0 = Instant::now();
        assert_eq!(c.authorize("made-up", t0), Err(ControlError::UnknownClient));
        let alice = c.open_session("Alice").unwrap();
        assert_eq!(alice.id.len(), 32, "128 random bits");
        assert_ne!(alice.id, c.open_session("Alice").unwrap().id);
        c.teleop(&alice.id, v(0.1, 0.0), t0).unwrap();
        // Others see the name, never the id.
        let status = c.status(t0);
        assert_eq!(status.lease_holder.as_deref(), Some("Alice"));
        assert!(!format!("{status:?}").contains(&alice.id));
        // Releasing in someone else's name does nothing; closing the session ends its lease.
        c.release("Alice");
        assert_eq!(c.status(t0).lease_holder.as_deref(), Some("Alice"));
        c.close_session(&alice.id);
        assert_eq!(c.status(t0).lease_holder, None);
        assert_eq!(c.authorize(&alice.id, t0), Err(ControlError::UnknownClient));
        assert!(
            c.authorize(ANONYMOUS, t0).is_ok(),
            "REST without an id is the api operator"
        );
    }

    #[test]
    fn a_request_is_granted_by_the_holder_or_by_its_silence() {
        let c = with_sessions(&["a", "b", "x"]);
        let t0 = Instant::now();
        c.authorize("a", t0).unwrap();
        // Free: a request takes it at once.
        c.release("a");
        c.request("b", t0).unwrap();
        assert_eq!(c.status(t0).lease_holder.as_deref(), Some("b"));
        // Held: the holder is asked and may refuse ...
        c.request("a", t0).unwrap();
        assert_eq!(c.view("b", t0), (true, true), "the holder sees the request");
        let waiting = c.status(t0).request.unwrap();
        assert_eq!(waiting.from, "a");
        assert!((waiting.seconds_left - REQUEST_TIMEOUT.as_secs_f64()).abs() < 1e-6);
        assert_eq!(
            c.answer("x", true, t0),
            Err(ControlError::NoRequest),
            "not the holder"
        );
        c.answer("b", false, t0).unwrap();
        assert_eq!(c.status(t0).lease_holder.as_deref(), Some("b"));
        assert!(c.status(t0).request.is_none());
        // ... or grant ...
        c.request("a", t0).unwrap();
        c.answer("b", true, t0).unwrap();
        assert_eq!(c.status(t0).lease_holder.as_deref(), Some("a"));
        // ... or say nothing, and the request wins after REQUEST_TIMEOUT.
        c.request("b", t0).unwrap();
        let before = t0 + REQUEST_TIMEOUT - Duration::from_millis(1);
        assert_eq!(c.status(before).lease_holder.as_deref(), Some("a"));
        assert_eq!(c.status(t0 + REQUEST_TIMEOUT).lease_holder.as_deref(), Some("b"));
        assert_eq!(
            c.teleop("a", v(0.1, 0.0), t0 + REQUEST_TIMEOUT),
            Err(ControlError::LeaseHeld { holder: "b".into() })
        );
    }

    /// A link that records what it was sent, and when.
    #[derive(Default)]
    struct SentLog(Mutex<Vec<(Instant, VelocityCommand)>>);

    impl RobotLink for SentLog {
        fn latest_frame(&self) -> Result<Option<Arc<mnav_robot::link::CameraFrame>>, mnav_robot::RobotError> {
            Ok(None)
        }
        fn odometry(&self) -> Option<mnav_robot::link::OdometryReading> {
            None
        }
        fn send_velocity(&self, command: VelocityCommand) -> Result<(), mnav_robot::RobotError> {
            self.0.lock().unwrap().push((Instant::now(), command));
            Ok(())
        }
        fn connection(&self) -> mnav_robot::link::ConnectionState {
            Default::default()
        }
    }

    #[tokio::test]
    async fn the_watchdog_sends_zero_within_250_ms_of_the_last_command() {
        let c = Arc::new(with_sessions(&["a"]));
        let log = Arc::new(SentLog::default());
        let (stop, stopped) = tokio::sync::watch::channel(false);
        let task = tokio::spawn(c.clone().run(log.clone(), stopped));
        let mut last_teleop = Instant::now();
        for _ in 0..10 {
            last_teleop = Instant::now();
            c.teleop("a", v(0.3, 0.0), last_teleop).unwrap();
            tokio::time::sleep(Duration::from_millis(40)).await;
        }
        tokio::time::sleep(Duration::from_millis(600)).await;
        stop.send(true).unwrap();
        task.await.unwrap();
        let sent = log.0.lock().unwrap().clone();
        let first_zero = sent
            .iter()
            .find(|(at, cmd)| *at > last_teleop && *cmd == VelocityCommand::STOP)
            .expect("a zero after the last command");
        let delay = first_zero.0 - last_teleop;
        assert!(delay <= Duration::from_millis(250), "zero after {delay:?}");
        assert!(
            sent.iter().any(|(_, cmd)| cmd.linear == 0.3),
            "teleop reached the link"
        );
        assert_eq!(sent.last().unwrap().1, VelocityCommand::STOP);
    }
}

//! `mnav-server`: the navigation server behind `mast3r-nav serve` — the axum app, its state and
//! the tasks around it. Plumbing only: the navigation agent is `mnav-nav`, the robot link
//! `mnav-robot`; this crate wires them to the store, the operators and the browser.
//!
//! - [`store`]: SQLite metadata and the data folder's files.
//! - [`robot`]: the robot link and the in-process simulator.
//! - [`control`]: teleop / autonomy arbitration, e-stop, control lease, watchdog.
//! - [`recorder`], [`maps`], [`nav`]: teach recording, map build jobs and goals, the navigation loop.
//! - [`api`], [`ws`], [`openapi`]: REST, WebSocket, the OpenAPI document.
//! - [`http`]: the HTTP listener with its timeouts and connection cap.

//!
//! ```no_run
//! # async fn run() -> anyhow::Result<()> {
//! use mnav_server::{App, ServeArgs, serve_on};
//! let args = ServeArgs::parse_from(["mast3r-nav", "--port", "0", "--zenoh-port", "0"])?;
//! let app = App::open(&args)?;
//! app.spawn_tasks();
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
//! serve_on(app, listener, std::future::pending()).await
//! # }
//! ```

pub mod api;
pub mod compute;
pub mod control;
pub mod http;
pub mod maps;
pub mod media;
pub mod meshcat;
pub mod nav;
pub mod openapi;
pub mod recorder;
pub mod robot;
pub mod store;
pub mod ws;
mod zenoh_args;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use mnav_protocol::api::{BinaryKind, Job, ServerMessage, Settings};
use mnav_robot::link::LinkOptions;
use mnav_sim::realtime::RealTimeConfig;
use mnav_sim::render::CameraSpec;
use tokio::sync::{broadcast, watch};

pub use crate::zenoh_args::ZenohArgs;

/// `mast3r-nav serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on; anything but loopback requires a token for control actions.
    #[arg(long, default_value = "127.0.0.1", env = "MNAV_HOST")]
    pub host: std::net::IpAddr,
    /// Port (0 picks a free one; the address is printed either way).
    #[arg(long, default_value_t = 8080, env = "MNAV_PORT")]
    pub port: u16,
    /// Folder for the database, recordings and maps.
    #[arg(long, env = "MNAV_DATA")]
    pub data: Option<PathBuf>,
    /// Token required for control actions (`Authorization: Bearer …`); generated and printed
    /// when the server listens beyond loopback without one.
    #[arg(long, env = "MNAV_TOKEN")]
    pub token: Option<String>,
    /// `sim` (the built-in simulator, in-process) or `zenoh` (a robot on the ROS 2 topics).
    #[arg(long, default_value = "sim")]
    pub robot: RobotKind,
    /// The simulated scene (`procedural:SEED:SIZE`, or a mesh file).
    #[arg(long, default_value = "procedural:1:small")]
    pub scene: String,
    /// The robot's ROS namespace.
    #[arg(long, default_value = "")]
    pub namespace: String,
    /// What new maps are built with — oracle (simulated recordings), rgbd (a camera with
    /// depth) or mast3r — saved as the `matcher` setting; without it the setting stands.
    #[arg(long)]
    pub matcher: Option<mnav_protocol::api::MapMatcher>,
    /// MASt3R checkpoint (.pth or .safetensors) for robots other than the simulator: maps of their
    /// recordings are matched with it, and navigation localises with it.
    #[arg(long, env = "MNAV_MAST3R_WEIGHTS")]
    pub mast3r_weights: Option<PathBuf>,
    /// Network sizes as JSON for a checkpoint that is not the released one.
    #[arg(long, requires = "mast3r_weights")]
    pub mast3r_config: Option<PathBuf>,
    /// Long side of MASt3R's input images.
    #[arg(long, default_value_t = 512)]
    pub mast3r_size: u32,
    /// Where MASt3R runs: cpu; wgpu (a real GPU through Vulkan / Metal / DX12, an error without
    /// one); auto (wgpu on a real GPU if there is one, else the CPU, saying why); wgpu:software
    /// (a software adapter, for tests); cuda / cuda:N in a build with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub mast3r_device: mnav_gpu::mast3r::Mast3rDevice,
    /// Where per-frame costmaps are computed: auto (a real GPU through wgpu if there is one, else
    /// the CPU), gpu (fail without one) or cpu.
    #[arg(long, env = "MNAV_COMPUTE", default_value = "auto")]
    pub compute: mnav_gpu::ComputeBackend,
    /// Publish the built-in simulated robot on the zenoh network (by default it is private to this
    /// server: its topics never leave the process, so other servers on the host do not see it and
    /// no other peer can drive it).
    #[arg(long)]
    pub expose_sim: bool,
    /// Recordings refuse to start with less than this many MiB free on the data folder's disk (and
    /// stop below a quarter of it).
    #[arg(long, default_value_t = 200, value_name = "MIB")]
    pub min_free_mib: u64,
    /// Camera images larger than this many pixels are refused (with a warning in the robot state).
    #[arg(long, default_value_t = mnav_robot::link::DEFAULT_MAX_IMAGE_PIXELS, value_name = "PIXELS")]
    pub max_image_pixels: u64,
    #[command(flatten)]
    pub http: http::HttpArgs,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RobotKind {
    Sim,
    Zenoh,
}

impl ServeArgs {
    /// `mast3r-nav` with no arguments: the defaults.
    pub fn defaults() -> Self {
        Self::parse_from(["mast3r-nav"]).unwrap_or_else(|e| e.exit())
    }

    /// The arguments of `mast3r-nav serve ARGS…` (the first item is the program name).
    pub fn parse_from<I, T>(args: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            serve: ServeArgs,
        }
        Wrapper::try_parse_from(args).map(|w| w.serve)
    }
}

/// The settings a fresh server starts with.
pub fn default_settings() -> Settings {
    Settings {
        record_distance: 0.3,
        record_angle_degrees: 15.0,
        max_linear: 0.5,
        max_angular: 1.0,
        goal_tolerance: f64::from(mnav_sim::episode::SUCCESS_DISTANCE),
        // The shipped PixelReact weights beat the analytic baseline on every task of the held-out
        // evaluation (weights/README.md).
        controller: mnav_protocol::api::NavController::PixelReact,
        lease_timeout_seconds: control::LEASE_TIMEOUT.as_secs_f64(),
        // The one that navigates without privileged information: the simulated robot has an
        // RGB-D camera, as many ground robots do (the oracle stays for comparison; a camera without
        // depth needs mast3r).
        matcher: mnav_protocol::api::MapMatcher::default(),
    }
}

/// An encoded image on its way to the dashboards (the newest one only).
#[derive(Debug, Clone)]
pub struct Encoded {
    /// The binary WebSocket message (kind byte, sequence, capture time, file).
    pub message: axum::body::Bytes,
}

/// Fan-out to WebSocket clients: the newest camera frame and costmap (watch: slow clients skip to
/// the newest), and a bounded queue of events and job updates.
#[derive(Debug)]
pub struct Hub {
    pub camera: watch::Sender<Option<Encoded>>,
    pub costmap: watch::Sender<Option<Encoded>>,
    pub events: broadcast::Sender<ServerMessage>,
}

impl Default for Hub {
    fn default() -> Self {
        Self {
            camera: watch::channel(None).0,
            costmap: watch::channel(None).0,
            events: broadcast::channel(256).0,
        }
    }
}

impl Hub {
    pub fn event(&self, level: &str, message: String) {
        tracing::info!("{level}: {message}");
        // No receiver (no dashboard open) is fine.
        let _ = self.events.send(ServerMessage::Event {
            level: level.to_string(),
            message,
        });
    }

    pub fn job(&self, job: &Job) {
        let _ = self.events.send(ServerMessage::Job { job: job.clone() });
    }
}

/// Everything the handlers share.
pub struct App {
    pub store: Arc<store::Store>,
    pub robot: Arc<robot::RobotHub>,
    pub control: Arc<control::Control>,
    pub settings: Arc<RwLock<Settings>>,
    pub recorder: recorder::Recorder,
    pub jobs: maps::Jobs,
    pub scenes: maps::SceneCache,
    /// MASt3R, when weights were given.
    pub mast3r: Option<Arc<mnav_nav::mast3r::Mast3rService>>,
    /// GPU or CPU for the per-frame costmaps.
    pub compute: Arc<compute::Compute>,
    pub navigator: nav::Navigator,
    pub hub: Arc<Hub>,
    /// Required for everything but the health check and the page when set.
    pub token: Option<String>,
    /// Bytes that must stay free for a recording to start.
    pub min_free_bytes: u64,
    /// Dashboard WebSocket connections left.
    pub viewers: Arc<tokio::sync::Semaphore>,
    /// 3D views of maps, built once and shared by their viewers.
    pub meshcat: meshcat::SceneCache,
    pub http_limits: http::HttpLimits,
    pub started: Instant,
    pub shutdown: watch::Sender<bool>,
    _session: zenoh::Session,
}

impl std::fmt::Debug for App {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("App").field("robot", &self.robot).finish()
    }
}

/// Where the data lives by default: `$XDG_DATA_HOME/mast3r-nav`, else `~/.local/share/mast3r-nav`.
pub fn default_data_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("XDG_DATA_HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir).join("mast3r-nav");
    }
    match std::env::var_os("HOME").filter(|d| !d.is_empty()) {
        Some(home) => PathBuf::from(home).join(".local/share/mast3r-nav"),
        None => PathBuf::from("mast3r-nav-data"),
    }
}

impl App {
    /// Opens the store, the zenoh session, the robot (starting the simulator if asked).
    pub fn open(args: &ServeArgs) -> Result<Arc<Self>> {
        let data = args.data.clone().unwrap_or_else(default_data_dir);
        let (store, swept) = store::Store::open_swept(&data)
            .with_context(|| format!("opening the data folder {}", data.display()))?;
        let store = Arc::new(store);
        if swept.deferred {
            tracing::warn!("the data folder's disk is full: browsing and driving work, writing does not");
        }
        let (session, endpoints) =
            mnav_robot::open_session(&args.zenoh.options()).context("opening the zenoh session")?;
        tracing::info!(
            "zenoh: listening on {:?}, connecting to {:?}",
            endpoints.listen,
            endpoints.connect
        );
        let mut settings = store.settings(&default_settings())?;
        if let Some(matcher) = args.matcher {
            settings.matcher = matcher;
            store.put_settings(&settings)?;
        }
        let scenes = maps::SceneCache::default();
        let compute = Arc::new(compute::Compute::start(args.compute)?);
        // The built-in robot's topics stay inside this process unless it is exposed.
        let locality = match (args.robot, args.expose_sim) {
            (RobotKind::Sim, false) => mnav_robot::node::Reach::Process,
            _ => mnav_robot::node::Reach::Network,
        };
        let sim = match args.robot {
            RobotKind::Sim => {
                let world = robot::SimWorld::spawn(
                    &session,
                    &args.scene,
                    CameraSpec::default(),
                    RealTimeConfig::default(),
                    compute.clone(),
                    locality,
                )?;
                scenes.insert(&world.source, world.scene.clone());
                Some(world)
            }
            RobotKind::Zenoh => None,
        };
        let link = LinkOptions {
            namespace: args.namespace.clone(),
            reach: locality,
            max_image_pixels: args.max_image_pixels,
            ..LinkOptions::default()
        };
        let robot = Arc::new(robot::RobotHub::open(&session, link, sim)?);
        let token = match (&args.token, args.host.is_loopback()) {
            (Some(t), _)
                if t.chars().count() < 16 || t.chars().any(|c| c.is_whitespace() || c.is_control()) =>
            {
                anyhow::bail!("--token must be at least 16 characters, without spaces")
            }
            (Some(t), _) => Some(t.clone()),
            (None, true) => None,
            (None, false) => {
                let t = random_token()?;
                eprintln!("control token (listening beyond loopback): {t}");
                Some(t)
            }
        };
        let control = Arc::new(control::Control::new(settings.max_linear, settings.max_angular));
        control.set_lease_timeout(std::time::Duration::from_secs_f64(settings.lease_timeout_seconds));
        let mast3r = match &args.mast3r_weights {
            Some(weights) => Some(Arc::new(
                mnav_nav::mast3r::Mast3rService::load_with(
                    &mnav_nav::mast3r::Mast3rSettings {
                        weights: weights.clone(),
                        config: args.mast3r_config.clone(),
                        size: args.mast3r_size,
                        device: args.mast3r_device.candle_name().into(),
                    },
                    compute.descriptor_search(),
                    |config, weights| {
                        let gpu = args.mast3r_device.accelerate(config, weights).map_err(|e| {
                            mnav_nav::NavError::Mast3r(mnav_matcher::MatcherError::Config(format!(
                                "MASt3R on wgpu: {e}"
                            )))
                        })?;
                        Ok(gpu.map(|g| g as Arc<dyn mnav_matcher::Mast3rBackend>))
                    },
                )
                .with_context(|| format!("loading MASt3R from {}", weights.display()))?,
            )),
            None => None,
        };
        Ok(Arc::new(Self {
            compute,
            store,
            robot,
            control,
            settings: Arc::new(RwLock::new(settings)),
            recorder: recorder::Recorder::default(),
            jobs: maps::Jobs::default(),
            scenes,
            mast3r,
            navigator: nav::Navigator::default(),
            hub: Arc::new(Hub::default()),
            token,
            min_free_bytes: args.min_free_mib.saturating_mul(1 << 20),
            viewers: Arc::new(tokio::sync::Semaphore::new(ws::MAX_VIEWERS)),
            meshcat: meshcat::SceneCache::default(),
            http_limits: args.http.limits(),
            started: Instant::now(),
            shutdown: watch::channel(false).0,
            _session: session,
        }))
    }

    pub fn settings(&self) -> Settings {
        self.settings
            .read()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone())
    }

    /// Starts the background tasks: the command arbiter, the camera encoder and the storage
    /// watch.
    pub fn spawn_tasks(self: &Arc<Self>) {
        let link: Arc<dyn mnav_robot::link::RobotLink> = self.robot.link.clone();
        tokio::spawn(self.control.clone().run(link, self.shutdown.subscribe()));
        tokio::spawn(camera_stream(self.clone()));
        tokio::spawn(storage_watch(self.clone()));
    }

    /// The data folder's disk as the dashboards show it.
    pub fn storage_status(&self) -> mnav_protocol::api::StorageStatus {
        let problem = match self.store.require_free(self.min_free_bytes, "recording") {
            Ok(()) => None,
            Err(e) => Some(e.to_string()),
        };
        mnav_protocol::api::StorageStatus {
            free_bytes: self.store.free_bytes(),
            min_free_bytes: self.min_free_bytes,
            problem,
        }
    }

    /// Stops everything that moves: navigation, recording, the simulator.
    pub async fn close(&self) {
        self.navigator.stop();
        if let Err(e) = self.recorder.stop(&self.store).await {
            tracing::warn!("stopping the recording: {e:#}");
        }
        let _ = self.shutdown.send(true);
        if let Some(sim) = &self.robot.sim {
            sim.shutdown();
        }
    }
}

fn random_token() -> Result<String> {
    let mut bytes = [0u8; 18];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut bytes))
        .context("reading /dev/urandom for a token")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Encodes each new camera frame as JPEG while any dashboard watches.
async fn camera_stream(app: Arc<App>) {
    let mut updates = app.robot.link.frame_updates();
    let mut shutdown = app.shutdown.subscribe();
    loop {
        tokio::select! {
            changed = updates.changed() => if changed.is_err() { break },
            _ = shutdown.changed() => break,
        }
        if app.hub.camera.receiver_count() == 0 {
            continue;
        }
        let Ok(Some(frame)) = mnav_robot::link::RobotLink::latest_frame(app.robot.link.as_ref()) else {
            continue;
        };
        let encoded = tokio::task::spawn_blocking(move || {
            media::jpeg(&frame.rgb, frame.width, frame.height).map(|jpeg| Encoded {
                message: BinaryKind::Camera
                    .frame(frame.sequence, frame.captured_at(), &jpeg)
                    .into(),
            })
        })
        .await;
        match encoded {
            Ok(Ok(e)) => {
                app.hub.camera.send_replace(Some(e));
            }
            Ok(Err(e)) => tracing::warn!("camera JPEG: {e}"),
            Err(e) => tracing::warn!("camera JPEG: {e}"),
        }
    }
}

/// Every few seconds: writes what a full disk held back, and warns once when the data folder goes
/// away.
async fn storage_watch(app: Arc<App>) {
    let mut shutdown = app.shutdown.subscribe();
    let mut ticker = tokio::time::interval(std::time::Duration::from_secs(2));
    let mut gone_reported = false;
    loop {
        tokio::select! {
            _ = ticker.tick() => {}
            _ = shutdown.changed() => break,
        }
        let store = app.store.clone();
        let checked = tokio::task::spawn_blocking(move || {
            store.flush_pending();
            store.check_present()
        })
        .await;
        match checked {
            Ok(Err(e)) if !gone_reported => {
                gone_reported = true;
                app.hub.event(
                    "error",
                    format!("{e}: nothing more can be stored; restart the server"),
                );
            }
            Ok(Ok(())) => gone_reported = false,
            _ => {}
        }
    }
}

/// `mast3r-nav serve`: runs until Ctrl-C or SIGTERM (what systemd and container runtimes send),
/// both stopping gracefully.
pub fn serve(args: ServeArgs) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        let app = App::open(&args)?;
        app.spawn_tasks();
        let addr = SocketAddr::new(args.host, args.port);
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .with_context(|| format!("listening on {addr}"))?;
        let local = listener.local_addr()?;
        // The one line tools wait for (tests read the port from it).
        println!("MASt3R-Nav dashboard: http://{local}/");
        use std::io::Write;
        std::io::stdout().flush()?;
        let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .context("listening for SIGTERM")?;
        serve_on(app, listener, async move {
            tokio::select! {
                interrupted = tokio::signal::ctrl_c() => {
                    if let Err(e) = interrupted {
                        tracing::warn!("waiting for Ctrl-C: {e}");
                    }
                }
                _ = terminate.recv() => tracing::info!("SIGTERM: stopping"),
            }
        })
        .await
    })
}

/// Serves `app` on `listener` until `shutdown` completes, then stops the robot and the loops.
pub async fn serve_on(
    app: Arc<App>,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let router = api::router(app.clone());
    let limits = app.http_limits;
    let served = http::serve(listener, router, limits, shutdown).await;
    app.close().await;
    served
}

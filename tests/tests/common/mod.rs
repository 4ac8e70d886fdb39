//! A server with the built-in simulated robot, in-process on a loopback port, for the tests.

#![allow(clippy::unwrap_used, clippy::expect_used, dead_code)]

use mnav_server::{App, ServeArgs, serve_on};
use mnav_sim::render::Pose2;
use mnav_tests::http;
use serde_json::Value;

pub const SCENE: &str = "procedural:1:small";

pub struct Server {
    pub app: std::sync::Arc<App>,
    pub addr: String,
    pub runtime: tokio::runtime::Runtime,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: Option<tokio::task::JoinHandle<Result<(), String>>>,
    _data: tempfile::TempDir,
}

impl Server {
    pub fn start() -> Self {
        Self::start_with(&[])
    }

    /// A server with extra `serve` arguments.
    pub fn start_with(extra: &[&str]) -> Self {
        let data = tempfile::tempdir().unwrap();
        let args = ServeArgs::parse_from(
            [
                "mast3r-nav",
                "--port",
                "0",
                "--zenoh-port",
                "0",
                "--scene",
                SCENE,
                "--data",
                data.path().to_str().unwrap(),
            ]
            .into_iter()
            .chain(extra.iter().copied()),
        )
        .unwrap();
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let (app, addr, done) = runtime.block_on(async {
            let app = App::open(&args).unwrap();
            let kept = app.clone();
            app.spawn_tasks();
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            let addr = listener.local_addr().unwrap().to_string();
            let done = tokio::spawn(async move {
                serve_on(app, listener, async {
                    let _ = stopped.await;
                })
                .await
                .map_err(|e| format!("{e:#}"))
            });
            (kept, addr, done)
        });
        Self {
            app,
            addr,
            runtime,
            stop: Some(stop),
            done: Some(done),
            _data: data,
        }
    }

    pub fn call(&self, method: &str, path: &str, body: Option<Value>) -> (u16, Value) {
        let text = body.map(|b| b.to_string());
        let reply = http(&self.addr, method, path, text.as_deref()).unwrap();
        let value = if reply.body.is_empty() {
            Value::Null
        } else {
            reply.json()
        };
        (reply.status, value)
    }

    pub fn ok(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let (status, value) = self.call(method, path, body);
        assert!((200..300).contains(&status), "{method} {path}: {status} {value}");
        value
    }

    pub fn sim_pose(&self) -> Pose2 {
        let p = &self.ok("GET", "/api/v1/sim", None)["pose"];
        Pose2 {
            x: p[0].as_f64().unwrap() as f32,
            z: p[1].as_f64().unwrap() as f32,
            yaw: p[2].as_f64().unwrap() as f32,
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(done) = self.done.take() {
            let result = self.runtime.block_on(done);
            if !std::thread::panicking() {
                result.unwrap().unwrap();
            }
        }
    }
}

pub use mnav_tests::wait_for;

//! What the server keeps across restarts: metadata in an embedded SQLite database, frames and maps
//! as files under one data folder.
//!
//! ```text
//! DATA/mast3r-nav.sqlite3              recordings, frames, maps, jobs, goals, settings
//! DATA/recordings/<id>/frames/NNNNNN.png
//! DATA/maps/<dir>/                    a teach bundle (meta.json, frames/, pointmaps/, matches/) + map.mnav
//! DATA/maps/<dir>/goals/<goal>.json    goal regions (FORMATS.md goal.json)
//! ```
//!
//! Every file is written atomically (temporary file, fsync, rename) before the row that names it is
//! committed, so a crash leaves either both or an unreferenced file, never a row without its file;
//! [`Store::open`] sweeps such leftovers (unfinished map folders, temporary files) away. Ids come
//! from SQLite (`AUTOINCREMENT`) inside the transaction that writes their row.
//! SQLite runs in WAL mode with `synchronous = FULL`, so a `kill -9` mid-recording loses at most the
//! frame in flight. One process owns a data folder (an exclusive lock on `DATA/.lock`), so the
//! database runs in exclusive locking mode: no shared-memory file, which lets a server start on a
//! full disk (it browses and drives; writes are refused with the reason).

use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};

use mnav_core::DepthImage;
use mnav_protocol::api::{GoalInfo, ImageSize, Job, MapInfo, RecordedFrame, Recording, Settings};
use rusqlite::{Connection, OptionalExtension, params};

/// Errors of the store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database {path}: {source}")]
    Database {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Corrupt(String),
    #[error(
        "the data folder {path} is in use by another mast3r-nav process (its lock file is held); \
         stop it or give this one another --data folder"
    )]
    Locked { path: PathBuf },
    #[error("{}", disk_message(path, *free, *margin, what))]
    DiskFull {
        path: PathBuf,
        free: u64,
        /// What must stay free (0: the disk is simply full).
        margin: u64,
        what: String,
    },
    #[error("the data folder {path} has gone (deleted or unmounted while the server ran)")]
    Gone { path: PathBuf },
}

fn disk_message(path: &Path, free: u64, margin: u64, what: &str) -> String {
    let mib = |b: u64| b as f64 / f64::from(1u32 << 20);
    if free == 0 || margin == 0 {
        format!(
            "the disk holding {} is full: {what} refused; free some space",
            path.display()
        )
    } else {
        format!(
            "the disk holding {} has {:.1} MiB free, below the margin of {:.0} MiB (--min-free-mib): {what} refused; free some space",
            path.display(),
            mib(free),
            mib(margin)
        )
    }
}

impl StoreError {
    /// Whether the error is the disk (or the database file) being full.
    pub fn is_disk_full(&self) -> bool {
        match self {
            Self::DiskFull { .. } => true,
            Self::Database { source, .. } => {
                source.sqlite_error_code() == Some(rusqlite::ErrorCode::DiskFull)
            }
            Self::Io { source, .. } => source.kind() == std::io::ErrorKind::StorageFull,
            _ => false,
        }
    }
}

type Result<T> = std::result::Result<T, StoreError>;

/// Why a job a previous process left running failed.
const LEFT_OVER_JOB: &str = "the server stopped during the job";

/// 2: `recordings.note` (why a recording stopped by itself).
const SCHEMA_VERSION: i64 = 2;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS recordings (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    state TEXT NOT NULL,
    started_at REAL NOT NULL,
    stopped_at REAL,
    width INTEGER,
    height INTEGER,
    intrinsics TEXT,
    sim TEXT,
    note TEXT
);
CREATE TABLE IF NOT EXISTS frames (
    recording INTEGER NOT NULL REFERENCES recordings(id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    stamp REAL NOT NULL,
    odom_x REAL NOT NULL,
    odom_y REAL NOT NULL,
    odom_yaw REAL NOT NULL,
    world TEXT,
    PRIMARY KEY (recording, idx)
);
CREATE TABLE IF NOT EXISTS maps (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    recording INTEGER NOT NULL,
    created_at REAL NOT NULL,
    dir TEXT NOT NULL,
    frames INTEGER NOT NULL,
    nodes INTEGER NOT NULL,
    edges INTEGER NOT NULL,
    bytes INTEGER NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    matcher TEXT NOT NULL,
    seconds TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    progress REAL NOT NULL,
    message TEXT NOT NULL,
    recording INTEGER NOT NULL,
    map INTEGER,
    created_at REAL NOT NULL,
    finished_at REAL
);
CREATE TABLE IF NOT EXISTS goals (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    map INTEGER NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    name TEXT NOT NULL,
    frame INTEGER NOT NULL,
    click_x INTEGER NOT NULL,
    click_y INTEGER NOT NULL,
    pixels INTEGER NOT NULL,
    bbox TEXT NOT NULL,
    region TEXT NOT NULL,
    reachable_nodes INTEGER NOT NULL,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS settings (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
";

/// The simulator's side of a recording: enough to re-render every frame (oracle matching).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimRecordingInfo {
    /// `SceneSource` text (`procedural:1:small`, a mesh path).
    pub scene: String,
    /// The camera the frames were rendered with.
    pub hfov_degrees: f32,
    pub camera_height: f32,
}

/// Pinhole intrinsics of a recording's camera.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StoredIntrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// A recording's row, with what the API does not show.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingRow {
    pub public: Recording,
    pub intrinsics: Option<StoredIntrinsics>,
    pub sim: Option<SimRecordingInfo>,
}

/// A map's row and its folder.
#[derive(Debug, Clone, PartialEq)]
pub struct MapRow {
    pub public: MapInfo,
    pub dir: PathBuf,
}

/// What [`Store::open`] cleared away from a previous process.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Sweep {
    /// Map folders no map row names (builds killed before they finished).
    pub map_folders: Vec<PathBuf>,
    /// Recording folders no recording row names.
    pub recording_folders: Vec<PathBuf>,
    /// Temporary files of atomic writes that never finished.
    pub temporary_files: Vec<PathBuf>,
    /// Whether the start-up bookkeeping could not be written (a full disk): it is retried later.
    pub deferred: bool,
}

/// The store: one database connection and the data folder.
#[derive(Debug)]
pub struct Store {
    db: Mutex<Connection>,
    root: PathBuf,
    db_path: PathBuf,
    /// Held for the store's life: one process per data folder.
    _lock: std::fs::File,
    /// Recordings stopped while their row could not be written (full disk): the stop is kept here,
    /// shown by every query, and written by [`Self::flush_pending`].
    pending_stops: Mutex<std::collections::BTreeMap<i64, PendingStop>>,
    /// The identity (device, inode) of the data folder when opened, to notice it being replaced.
    identity: Option<(u64, u64)>,
    /// Jobs a previous process left running, to be marked failed when there is space (see
    /// [`Self::flush_pending`]).
    left_over_jobs: Mutex<Vec<i64>>,
}

#[derive(Debug, Clone, PartialEq)]
struct PendingStop {
    /// `stopped`, or `interrupted` for a recording a previous process left running.
    state: &'static str,
    at: f64,
    note: Option<String>,
}

/// Bytes free for unprivileged writes on the filesystem holding `path`.
pub fn free_bytes(path: &Path) -> Option<u64> {
    let stat = rustix::fs::statvfs(path).ok()?;
    Some(stat.f_bavail.saturating_mul(stat.f_frsize))
}

fn folder_identity(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

/// A stored frame's odometry `[x, y, yaw]` as a pose (ROS axes).
pub fn odometry_pose(frame: &RecordedFrame) -> nalgebra::Isometry2<f64> {
    let [x, y, yaw] = frame.odometry;
    nalgebra::Isometry2::new(nalgebra::Vector2::new(x, y), yaw)
}

/// Seconds since the Unix epoch.
pub fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl Store {
    /// Opens (or creates) the store in `root`, locking it for this process. Recordings left
    /// `recording` and jobs left running by a previous process are marked `interrupted` / `failed`,
    /// and what they left half-written is removed (see [`Sweep`]). On a full disk the store still
    /// opens: that bookkeeping is deferred and reads work.
    pub fn open(root: &Path) -> Result<Self> {
        Self::open_swept(root).map(|(store, _)| store)
    }

    /// [`Self::open`], saying what was swept.
    pub fn open_swept(root: &Path) -> Result<(Self, Sweep)> {
        for sub in ["recordings", "maps"] {
            let dir = root.join(sub);
            std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io { path: dir, source })?;
        }
        let lock_path = root.join(".lock");
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|source| StoreError::Io {
                path: lock_path.clone(),
                source,
            })?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(StoreError::Locked {
                    path: root.to_path_buf(),
                });
            }
            Err(std::fs::TryLockError::Error(source)) => {
                return Err(StoreError::Io {
                    path: lock_path,
                    source,
                });
            }
        }
        let db_path = root.join("mast3r-nav.sqlite3");
        let database = |source| StoreError::Database {
            path: db_path.clone(),
            source,
        };
        let db = Connection::open(&db_path).map_err(database)?;
        // Exclusive locking before WAL: SQLite then keeps the WAL index in memory, not in a -shm
        // file that a full disk could not hold (the folder lock already makes this process the
        // only user).
        db.execute_batch(
            "PRAGMA locking_mode = EXCLUSIVE; PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL;
             PRAGMA foreign_keys = ON;",
        )
        .map_err(database)?;
        let version: i64 = db
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(database)?;
        if version > SCHEMA_VERSION {
            return Err(StoreError::Corrupt(format!(
                "{}: schema version {version} is newer than this server's ({SCHEMA_VERSION}); upgrade mast3r-nav",
                db_path.display()
            )));
        }
        let store = Self {
            db: Mutex::new(db),
            root: root.to_path_buf(),
            db_path,
            _lock: lock,
            pending_stops: Mutex::default(),
            identity: folder_identity(root),
            left_over_jobs: Mutex::default(),
        };
        let mut sweep = Sweep::default();
        // Writes only for a fresh or older database (a current one opens without writing).
        store.migrate(version)?;
        match store.mark_left_over() {
            Ok(()) => {}
            Err(e) if e.is_disk_full() => {
                tracing::warn!("start-up bookkeeping deferred: {e}");
                sweep.deferred = true;
                // Shown as interrupted meanwhile: nothing records them.
                let at = now();
                let left: Vec<i64> = store
                    .conn()
                    .prepare("SELECT id FROM recordings WHERE state = 'recording'")
                    .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
                    .map_err(|e| store.err(e))?;
                let mut pending = store.pending();
                for id in left {
                    pending.insert(
                        id,
                        PendingStop {
                            state: "interrupted",
                            at,
                            note: None,
                        },
                    );
                }
                drop(pending);
                let jobs: Vec<i64> = store
                    .conn()
                    .prepare("SELECT id FROM jobs WHERE state IN ('queued', 'running')")
                    .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
                    .map_err(|e| store.err(e))?;
                *store.left_over_jobs() = jobs;
            }
            Err(e) => return Err(e),
        }
        store.sweep(&mut sweep)?;
        Ok((store, sweep))
    }

    fn migrate(&self, version: i64) -> Result<()> {
        let conn = self.conn();
        if version == 1 {
            conn.execute_batch("ALTER TABLE recordings ADD COLUMN note TEXT")
                .map_err(|e| self.err(e))?;
        }
        if version < SCHEMA_VERSION {
            conn.execute_batch(SCHEMA).map_err(|e| self.err(e))?;
            conn.execute_batch(&format!("PRAGMA user_version = {SCHEMA_VERSION}"))
                .map_err(|e| self.err(e))?;
        }
        Ok(())
    }

    /// Marks what a previous process left running as ended.
    fn mark_left_over(&self) -> Result<()> {
        let conn = self.conn();
        let t = now();
        conn.execute(
            "UPDATE recordings SET state = 'interrupted', stopped_at = ?1 WHERE state = 'recording'",
            [t],
        )
        .map_err(|e| self.err(e))?;
        drop(conn);
        self.fail_left_over_jobs(None)
    }

    /// Marks jobs left queued or running (`only` that one, or all) as failed.
    fn fail_left_over_jobs(&self, only: Option<i64>) -> Result<()> {
        self.conn()
            .execute(
                "UPDATE jobs SET state = 'failed', message = ?1, finished_at = ?2
                 WHERE state IN ('queued', 'running') AND (?3 IS NULL OR id = ?3)",
                params![LEFT_OVER_JOB, now(), only],
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }

    fn left_over_jobs(&self) -> MutexGuard<'_, Vec<i64>> {
        self.left_over_jobs.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Removes map and recording folders no row names, and temporary files of unfinished atomic
    /// writes. Runs before anything is written, so nothing of this process is in flight.
    fn sweep(&self, sweep: &mut Sweep) -> Result<()> {
        let referenced_maps: std::collections::BTreeSet<PathBuf> =
            self.maps()?.into_iter().map(|m| m.dir).collect();
        let recordings: std::collections::BTreeSet<String> = self
            .conn()
            .prepare("SELECT id FROM recordings")
            .and_then(|mut s| {
                s.query_map([], |r| r.get::<_, i64>(0))?
                    .map(|id| id.map(|id| id.to_string()))
                    .collect::<std::result::Result<_, _>>()
            })
            .map_err(|e| self.err(e))?;
        for entry in read_dir(&self.root.join("maps"))? {
            if entry.is_dir() && !referenced_maps.contains(&entry) {
                remove_dir(&entry)?;
                sweep.map_folders.push(entry);
            }
        }
        for entry in read_dir(&self.root.join("recordings"))? {
            let named = entry
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| recordings.contains(n));
            if entry.is_dir() && !named {
                remove_dir(&entry)?;
                sweep.recording_folders.push(entry);
            }
        }
        remove_temporary_files(&self.root, &mut sweep.temporary_files)?;
        if sweep != &Sweep::default() {
            tracing::info!(
                "data folder swept: {} unfinished map folder(s), {} orphaned recording folder(s), {} temporary file(s) removed",
                sweep.map_folders.len(),
                sweep.recording_folders.len(),
                sweep.temporary_files.len()
            );
        }
        Ok(())
    }

    /// The data folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Bytes free on the data folder's disk (`None` if it cannot be asked).
    pub fn free_bytes(&self) -> Option<u64> {
        free_bytes(&self.root)
    }

    /// Refuses `what` unless at least `margin` bytes are free.
    pub fn require_free(&self, margin: u64, what: &str) -> Result<()> {
        self.check_present()?;
        match self.free_bytes() {
            Some(free) if free < margin => Err(StoreError::DiskFull {
                path: self.root.clone(),
                free,
                margin,
                what: what.to_string(),
            }),
            _ => Ok(()),
        }
    }

    /// Fails if the data folder was deleted or replaced since the store opened it.
    pub fn check_present(&self) -> Result<()> {
        let now = folder_identity(&self.root);
        let db = folder_identity(&self.db_path);
        if now.is_none() || db.is_none() || (self.identity.is_some() && now != self.identity) {
            return Err(StoreError::Gone {
                path: self.root.clone(),
            });
        }
        Ok(())
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock leaves the connection usable (SQLite rolls back).
        self.db.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn err(&self, source: rusqlite::Error) -> StoreError {
        StoreError::Database {
            path: self.db_path.clone(),
            source,
        }
    }

    // ---- recordings ----

    /// Starts a recording row.
    pub fn create_recording(&self, name: &str, sim: Option<&SimRecordingInfo>) -> Result<i64> {
        let sim = sim.map(json).transpose()?;
        let conn = self.conn();
        conn.execute(
            "INSERT INTO recordings (name, state, started_at, sim) VALUES (?1, 'recording', ?2, ?3)",
            params![name, now(), sim],
        )
        .map_err(|e| self.err(e))?;
        let id = conn.last_insert_rowid();
        drop(conn);
        let dir = self.recording_frames_dir(id);
        std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io { path: dir, source })?;
        Ok(id)
    }

    pub fn recording_dir(&self, id: i64) -> PathBuf {
        self.root.join("recordings").join(id.to_string())
    }

    fn recording_frames_dir(&self, id: i64) -> PathBuf {
        self.recording_dir(id).join(mnav_bundle::FRAMES_FOLDER)
    }

    /// The image file of a recorded frame.
    pub fn frame_image_path(&self, recording: i64, index: u32) -> PathBuf {
        self.recording_frames_dir(recording)
            .join(mnav_bundle::frame_image_name(index))
    }

    /// Sets the camera of a recording (from its first frame).
    pub fn set_recording_camera(
        &self,
        id: i64,
        size: ImageSize,
        intrinsics: Option<StoredIntrinsics>,
    ) -> Result<()> {
        let intrinsics = intrinsics.as_ref().map(json).transpose()?;
        self.conn()
            .execute(
                "UPDATE recordings SET width = ?2, height = ?3, intrinsics = ?4 WHERE id = ?1",
                params![id, size.width, size.height, intrinsics],
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }

    /// Stores one frame: the PNG first (atomically), then its row.
    pub fn add_frame(
        &self,
        recording: i64,
        frame: &RecordedFrame,
        rgb: &[u8],
        size: ImageSize,
        depth: Option<&DepthImage>,
    ) -> Result<()> {
        let index = frame.index;
        let dir = self.recording_dir(recording);
        let written = mnav_bundle::write_frame_png(&dir, index, size.width, size.height, rgb)
            .and_then(|()| depth.map_or(Ok(()), |d| mnav_bundle::write_depth_png(&dir, index, d)));
        written.map_err(|e| StoreError::Io {
            path: self.frame_image_path(recording, index),
            source: std::io::Error::other(e.to_string()),
        })?;
        let world = frame.world.as_ref().map(json).transpose()?;
        let p = frame.odometry;
        self.conn()
            .execute(
                "INSERT INTO frames (recording, idx, stamp, odom_x, odom_y, odom_yaw, world)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                params![recording, index, frame.stamp, p[0], p[1], p[2], world],
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }

    /// Ends a recording (`stopped`, with `note` saying why when it stopped by itself). A stop
    /// always takes effect: when its row cannot be written (full disk) it is kept in memory, shown
    /// by every query, and written by [`Self::flush_pending`]; `Ok(false)` says so.
    pub fn stop_recording(&self, id: i64, note: Option<&str>) -> Result<bool> {
        let stop = PendingStop {
            state: "stopped",
            at: now(),
            note: note.map(str::to_string),
        };
        match self.write_stop(id, &stop) {
            Ok(()) => Ok(true),
            Err(e) if e.is_disk_full() || matches!(e, StoreError::Database { .. }) => {
                tracing::warn!("recording {id}: the stop is kept in memory until it can be written: {e}");
                self.pending().insert(id, stop);
                Ok(false)
            }
            Err(e) => Err(e),
        }
    }

    fn write_stop(&self, id: i64, stop: &PendingStop) -> Result<()> {
        self.conn()
            .execute(
                "UPDATE recordings SET state = ?4, stopped_at = ?2, note = COALESCE(?3, note)
                 WHERE id = ?1 AND state = 'recording'",
                params![id, stop.at, stop.note, stop.state],
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }

    fn pending(&self) -> MutexGuard<'_, std::collections::BTreeMap<i64, PendingStop>> {
        self.pending_stops.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Writes the stops and start-up bookkeeping that a full disk held back; returns how many
    /// stops are still waiting.
    pub fn flush_pending(&self) -> usize {
        let jobs = std::mem::take(&mut *self.left_over_jobs());
        let unwritten: Vec<i64> = jobs
            .into_iter()
            .filter(|id| self.fail_left_over_jobs(Some(*id)).is_err())
            .collect();
        self.left_over_jobs().extend(unwritten);
        let waiting: Vec<(i64, PendingStop)> =
            self.pending().iter().map(|(id, s)| (*id, s.clone())).collect();
        for (id, stop) in waiting {
            if self.write_stop(id, &stop).is_ok() {
                self.pending().remove(&id);
            }
        }
        self.pending().len()
    }

    pub fn recording(&self, id: i64) -> Result<Option<RecordingRow>> {
        Ok(self
            .query_recordings("WHERE r.id = ?1", params![id])?
            .into_iter()
            .next())
    }

    pub fn recordings(&self) -> Result<Vec<RecordingRow>> {
        self.query_recordings("", [])
    }

    fn query_recordings(&self, filter: &str, args: impl rusqlite::Params) -> Result<Vec<RecordingRow>> {
        let conn = self.conn();
        let sql = format!(
            "SELECT r.id, r.name, r.state, r.started_at, r.stopped_at, r.width, r.height, r.intrinsics, r.sim,
                    (SELECT COUNT(*) FROM frames f WHERE f.recording = r.id), r.note
             FROM recordings r {filter} ORDER BY r.id"
        );
        let mut statement = conn.prepare(&sql).map_err(|e| self.err(e))?;
        let rows = statement
            .query_map(args, |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, f64>(3)?,
                    r.get::<_, Option<f64>>(4)?,
                    r.get::<_, Option<u32>>(5)?,
                    r.get::<_, Option<u32>>(6)?,
                    r.get::<_, Option<String>>(7)?,
                    r.get::<_, Option<String>>(8)?,
                    r.get::<_, i64>(9)?,
                    r.get::<_, Option<String>>(10)?,
                ))
            })
            .map_err(|e| self.err(e))?
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| self.err(e))?;
        drop(statement);
        drop(conn);
        let pending = self.pending().clone();
        rows.into_iter()
            .map(
                |(id, name, state, started_at, stopped_at, width, height, intrinsics, sim, frames, note)| {
                    let (state, stopped_at, note) = match pending.get(&id) {
                        Some(p) if state == "recording" => {
                            (p.state.to_string(), Some(p.at), p.note.clone().or(note))
                        }
                        _ => (state, stopped_at, note),
                    };
                    let camera = width
                        .zip(height)
                        .map(|(width, height)| ImageSize { width, height });
                    let sim: Option<SimRecordingInfo> = sim.as_deref().map(from_json).transpose()?;
                    Ok(RecordingRow {
                        public: Recording {
                            id,
                            name,
                            state,
                            frames: frames as u64,
                            route_length: self.route_length(id)?,
                            started_at,
                            stopped_at,
                            camera,
                            simulated: sim.is_some(),
                            note,
                        },
                        intrinsics: intrinsics.as_deref().map(from_json).transpose()?,
                        sim,
                    })
                },
            )
            .collect()
    }

    /// Metres of odometry between consecutive stored frames.
    fn route_length(&self, recording: i64) -> Result<f64> {
        let frames = self.frames(recording)?;
        Ok(frames
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0].odometry, w[1].odometry);
                (b[0] - a[0]).hypot(b[1] - a[1])
            })
            .fold(0.0, |total, step| total + step))
    }

    pub fn frames(&self, recording: i64) -> Result<Vec<RecordedFrame>> {
        let conn = self.conn();
        let mut statement = conn
            .prepare(
                "SELECT idx, stamp, odom_x, odom_y, odom_yaw, world FROM frames WHERE recording = ?1 ORDER BY idx",
            )
            .map_err(|e| self.err(e))?;
        let rows = statement
            .query_map([recording], |r| {
                Ok((
                    r.get::<_, u32>(0)?,
                    r.get::<_, f64>(1)?,
                    [r.get::<_, f64>(2)?, r.get::<_, f64>(3)?, r.get::<_, f64>(4)?],
                    r.get::<_, Option<String>>(5)?,
                ))
            })
            .map_err(|e| self.err(e))?
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| self.err(e))?;
        rows.into_iter()
            .map(|(index, stamp, odometry, world)| {
                Ok(RecordedFrame {
                    index,
                    stamp,
                    odometry,
                    world: world.as_deref().map(from_json).transpose()?,
                })
            })
            .collect()
    }

    /// Deletes a recording's rows and files (maps built from it keep their own copies).
    pub fn delete_recording(&self, id: i64) -> Result<bool> {
        let deleted = self
            .conn()
            .execute("DELETE FROM recordings WHERE id = ?1", [id])
            .map_err(|e| self.err(e))?;
        remove_dir(&self.recording_dir(id))?;
        Ok(deleted > 0)
    }

    // ---- jobs ----

    pub fn create_job(&self, kind: &str, recording: i64) -> Result<Job> {
        let conn = self.conn();
        let created_at = now();
        conn.execute(
            "INSERT INTO jobs (kind, state, progress, message, recording, created_at)
             VALUES (?1, 'queued', 0, 'queued', ?2, ?3)",
            params![kind, recording, created_at],
        )
        .map_err(|e| self.err(e))?;
        Ok(Job {
            id: conn.last_insert_rowid(),
            kind: kind.to_string(),
            state: "queued".into(),
            progress: 0.0,
            message: "queued".into(),
            recording,
            map: None,
            created_at,
            finished_at: None,
        })
    }

    /// Writes a job's state (progress, message, result).
    pub fn update_job(&self, job: &Job) -> Result<()> {
        self.conn()
            .execute(
                "UPDATE jobs SET state = ?2, progress = ?3, message = ?4, map = ?5, finished_at = ?6 WHERE id = ?1",
                params![job.id, job.state, job.progress, job.message, job.map, job.finished_at],
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }

    pub fn jobs(&self) -> Result<Vec<Job>> {
        self.query_jobs("", [])
    }

    pub fn job(&self, id: i64) -> Result<Option<Job>> {
        Ok(self.query_jobs("WHERE id = ?1", [id])?.into_iter().next())
    }

    fn query_jobs(&self, filter: &str, args: impl rusqlite::Params) -> Result<Vec<Job>> {
        let conn = self.conn();
        let sql = format!(
            "SELECT id, kind, state, progress, message, recording, map, created_at, finished_at
             FROM jobs {filter} ORDER BY id"
        );
        let mut statement = conn.prepare(&sql).map_err(|e| self.err(e))?;
        let rows = statement
            .query_map(args, |r| {
                Ok(Job {
                    id: r.get(0)?,
                    kind: r.get(1)?,
                    state: r.get(2)?,
                    progress: r.get(3)?,
                    message: r.get(4)?,
                    recording: r.get(5)?,
                    map: r.get(6)?,
                    created_at: r.get(7)?,
                    finished_at: r.get(8)?,
                })
            })
            .map_err(|e| self.err(e))?
            .collect::<std::result::Result<Vec<Job>, _>>()
            .map_err(|e| self.err(e))?;
        drop(statement);
        drop(conn);
        // Jobs a previous process left running, while a full disk keeps them from being marked.
        let left = self
            .left_over_jobs
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        Ok(rows
            .into_iter()
            .map(|mut job| {
                if left.contains(&job.id) && matches!(job.state.as_str(), "queued" | "running") {
                    job.state = "failed".into();
                    job.message = LEFT_OVER_JOB.into();
                }
                job
            })
            .collect())
    }

    // ---- maps ----

    /// A fresh folder for a map being built (named after its job).
    pub fn new_map_dir(&self, job: i64) -> Result<PathBuf> {
        let dir = self.root.join("maps").join(format!("job-{job}"));
        remove_dir(&dir)?;
        std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io {
            path: dir.clone(),
            source,
        })?;
        Ok(dir)
    }

    /// Registers a built map whose files are complete in `dir`.
    pub fn insert_map(&self, info: &MapInfo, dir: &Path) -> Result<i64> {
        let relative = dir
            .strip_prefix(&self.root)
            .unwrap_or(dir)
            .to_string_lossy()
            .into_owned();
        let conn = self.conn();
        conn.execute(
            "INSERT INTO maps (name, recording, created_at, dir, frames, nodes, edges, bytes, width, height, matcher, seconds)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)",
            params![
                info.name,
                info.recording,
                info.created_at,
                relative,
                info.frames,
                info.nodes,
                info.edges,
                info.bytes,
                info.camera.width,
                info.camera.height,
                info.matcher.name(),
                json(&info.seconds)?
            ],
        )
        .map_err(|e| self.err(e))?;
        Ok(conn.last_insert_rowid())
    }

    pub fn maps(&self) -> Result<Vec<MapRow>> {
        self.query_maps("", [])
    }

    pub fn map(&self, id: i64) -> Result<Option<MapRow>> {
        Ok(self.query_maps("WHERE id = ?1", [id])?.into_iter().next())
    }

    fn query_maps(&self, filter: &str, args: impl rusqlite::Params) -> Result<Vec<MapRow>> {
        let conn = self.conn();
        let sql = format!(
            "SELECT id, name, recording, created_at, dir, frames, nodes, edges, bytes, width, height, matcher, seconds
             FROM maps {filter} ORDER BY id"
        );
        let mut statement = conn.prepare(&sql).map_err(|e| self.err(e))?;
        let rows = statement
            .query_map(args, |r| {
                Ok((
                    MapInfo {
                        id: r.get(0)?,
                        name: r.get(1)?,
                        recording: r.get(2)?,
                        created_at: r.get(3)?,
                        frames: r.get(5)?,
                        nodes: r.get(6)?,
                        edges: r.get(7)?,
                        bytes: r.get(8)?,
                        camera: ImageSize {
                            width: r.get(9)?,
                            height: r.get(10)?,
                        },
                        matcher: r.get::<_, String>(11)?.parse().map_err(|e: String| {
                            rusqlite::Error::FromSqlConversionFailure(
                                11,
                                rusqlite::types::Type::Text,
                                e.into(),
                            )
                        })?,
                        seconds: Default::default(),
                    },
                    r.get::<_, String>(4)?,
                    r.get::<_, String>(12)?,
                ))
            })
            .map_err(|e| self.err(e))?
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| self.err(e))?;
        rows.into_iter()
            .map(|(mut public, dir, seconds)| {
                public.seconds = from_json(&seconds)?;
                Ok(MapRow {
                    public,
                    dir: self.root.join(dir),
                })
            })
            .collect()
    }

    /// Deletes a map, its goals and its folder.
    pub fn delete_map(&self, id: i64) -> Result<bool> {
        let Some(row) = self.map(id)? else {
            return Ok(false);
        };
        self.conn()
            .execute("DELETE FROM maps WHERE id = ?1", [id])
            .map_err(|e| self.err(e))?;
        remove_dir(&row.dir)?;
        Ok(true)
    }

    // ---- goals ----

    /// Registers a goal: its id comes from the database inside the transaction that inserts its
    /// row, `write_region(id)` writes its region file (with [`Self::goal_path`]) before the row is
    /// committed, and nothing is kept if it fails. Concurrent clicks cannot share an id or a file.
    pub fn insert_goal<E>(
        &self,
        goal: &GoalInfo,
        write_region: impl FnOnce(i64) -> std::result::Result<(), E>,
    ) -> std::result::Result<GoalInfo, InsertError<E>> {
        let mut conn = self.conn();
        let transaction = conn.transaction().map_err(|e| InsertError::Store(self.err(e)))?;
        transaction
            .execute(
                "INSERT INTO goals (map, name, frame, click_x, click_y, pixels, bbox, region, reachable_nodes, created_at)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
                params![
                    goal.map,
                    goal.name,
                    goal.frame,
                    goal.click[0],
                    goal.click[1],
                    goal.pixels,
                    json(&goal.bbox).map_err(InsertError::Store)?,
                    goal.region,
                    goal.reachable_nodes,
                    goal.created_at
                ],
            )
            .map_err(|e| InsertError::Store(self.err(e)))?;
        let id = transaction.last_insert_rowid();
        write_region(id).map_err(InsertError::Write)?;
        transaction
            .commit()
            .map_err(|e| InsertError::Store(self.err(e)))?;
        Ok(GoalInfo { id, ..goal.clone() })
    }

    pub fn goal_path(&self, map: &MapRow, goal: i64) -> PathBuf {
        map.dir.join("goals").join(format!("{goal}.json"))
    }

    pub fn goals(&self, map: Option<i64>) -> Result<Vec<GoalInfo>> {
        match map {
            Some(m) => self.query_goals("WHERE map = ?1", [m]),
            None => self.query_goals("", []),
        }
    }

    pub fn goal(&self, id: i64) -> Result<Option<GoalInfo>> {
        Ok(self.query_goals("WHERE id = ?1", [id])?.into_iter().next())
    }

    fn query_goals(&self, filter: &str, args: impl rusqlite::Params) -> Result<Vec<GoalInfo>> {
        let conn = self.conn();
        let sql = format!(
            "SELECT id, map, name, frame, click_x, click_y, pixels, bbox, region, reachable_nodes, created_at
             FROM goals {filter} ORDER BY id"
        );
        let mut statement = conn.prepare(&sql).map_err(|e| self.err(e))?;
        let rows = statement
            .query_map(args, |r| {
                Ok((
                    GoalInfo {
                        id: r.get(0)?,
                        map: r.get(1)?,
                        name: r.get(2)?,
                        frame: r.get(3)?,
                        click: [r.get(4)?, r.get(5)?],
                        pixels: r.get(6)?,
                        bbox: [0; 4],
                        region: r.get(8)?,
                        reachable_nodes: r.get(9)?,
                        created_at: r.get(10)?,
                    },
                    r.get::<_, String>(7)?,
                ))
            })
            .map_err(|e| self.err(e))?
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| self.err(e))?;
        rows.into_iter()
            .map(|(mut goal, bbox)| {
                goal.bbox = from_json(&bbox)?;
                Ok(goal)
            })
            .collect()
    }

    pub fn delete_goal(&self, id: i64) -> Result<bool> {
        let Some(goal) = self.goal(id)? else {
            return Ok(false);
        };
        self.conn()
            .execute("DELETE FROM goals WHERE id = ?1", [id])
            .map_err(|e| self.err(e))?;
        if let Some(map) = self.map(goal.map)? {
            let path = self.goal_path(&map, id);
            match std::fs::remove_file(&path) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(source) => return Err(StoreError::Io { path, source }),
            }
        }
        Ok(true)
    }

    // ---- settings ----

    /// The stored settings, or `defaults` where none were stored.
    pub fn settings(&self, defaults: &Settings) -> Result<Settings> {
        let stored: Option<String> = self
            .conn()
            .query_row("SELECT value FROM settings WHERE key = 'settings'", [], |r| {
                r.get(0)
            })
            .optional()
            .map_err(|e| self.err(e))?;
        match stored {
            Some(text) => from_json(&text),
            None => Ok(defaults.clone()),
        }
    }

    pub fn put_settings(&self, settings: &Settings) -> Result<()> {
        self.conn()
            .execute(
                "INSERT INTO settings (key, value) VALUES ('settings', ?1)
                 ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                [json(settings)?],
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }
}

fn json<T: serde::Serialize + ?Sized>(value: &T) -> Result<String> {
    serde_json::to_string(value).map_err(|e| StoreError::Corrupt(format!("cannot encode a value: {e}")))
}

fn from_json<T: serde::de::DeserializeOwned>(text: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(format!("stored value {text:?}: {e}")))
}

/// Why [`Store::insert_goal`] failed: the database, or the caller's file write.
#[derive(Debug, thiserror::Error)]
pub enum InsertError<E> {
    #[error(transparent)]
    Store(StoreError),
    #[error("writing the goal's region: {0}")]
    Write(E),
}

/// The entries of a folder (none if it does not exist).
fn read_dir(dir: &Path) -> Result<Vec<PathBuf>> {
    match std::fs::read_dir(dir) {
        Ok(entries) => entries
            .map(|e| e.map(|e| e.path()))
            .collect::<std::io::Result<Vec<_>>>()
            .map_err(|source| StoreError::Io {
                path: dir.to_path_buf(),
                source,
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(source) => Err(StoreError::Io {
            path: dir.to_path_buf(),
            source,
        }),
    }
}

/// Whether `name` is a temporary file of [`mnav_core::atomic_write::write_atomic`]
/// (`.<name>.tmp-<pid>-<n>`).
fn is_temporary_file(name: &str) -> bool {
    name.starts_with('.')
        && name.rsplit_once(".tmp-").is_some_and(|(_, tail)| {
            tail.split('-')
                .all(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
        })
}

fn remove_temporary_files(dir: &Path, removed: &mut Vec<PathBuf>) -> Result<()> {
    for entry in read_dir(dir)? {
        let name = entry.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        if entry.is_dir() {
            remove_temporary_files(&entry, removed)?;
        } else if is_temporary_file(name) {
            std::fs::remove_file(&entry).map_err(|source| StoreError::Io {
                path: entry.clone(),
                source,
            })?;
            removed.push(entry);
        }
    }
    Ok(())
}

fn remove_dir(dir: &Path) -> Result<()> {
    match std::fs::remove_dir_all(dir) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(source) => Err(StoreError::Io {
            path: dir.to_path_buf(),
            source,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(index: u32, x: f64) -> RecordedFrame {
        RecordedFrame {
            index,
            stamp: f64::from(index) * 0.1,
            odometry: [x, 0.0, 0.0],
            world: Some([x as f32, 1.0, 0.5]),
        }
    }

    #[test]
    fn recordings_survive_a_reopen_and_an_interrupted_one_is_marked() {
        let dir = tempfile::tempdir().unwrap();
        let size = ImageSize { width: 4, height: 2 };
        let rgb = vec![7u8; 4 * 2 * 3];
        let sim = SimRecordingInfo {
            scene: "procedural:1:small".into(),
            hfov_degrees: 120.0,
            camera_height: 0.4,
        };
        let id = {
            let store = Store::open(dir.path()).unwrap();
            let id = store.create_recording("hall", Some(&sim)).unwrap();
            store.set_recording_camera(id, size, None).unwrap();
            store.add_frame(id, &frame(0, 0.0), &rgb, size, None).unwrap();
            store.add_frame(id, &frame(1, 0.5), &rgb, size, None).unwrap();
            id
            // Dropped without stop: as after a crash.
        };
        let store = Store::open(dir.path()).unwrap();
        let row = store.recording(id).unwrap().unwrap();
        assert_eq!(row.public.state, "interrupted");
        assert_eq!(row.public.frames, 2);
        assert!((row.public.route_length - 0.5).abs() < 1e-9);
        assert_eq!(row.sim, Some(sim));
        assert_eq!(row.public.camera, Some(size));
        let frames = store.frames(id).unwrap();
        assert_eq!(frames[1], frame(1, 0.5));
        assert!(store.frame_image_path(id, 1).exists());
        assert!(store.delete_recording(id).unwrap());
        assert!(store.recording(id).unwrap().is_none());
        assert!(!store.recording_dir(id).exists());
    }

    #[test]
    fn jobs_left_running_fail_on_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let job = {
            let store = Store::open(dir.path()).unwrap();
            let mut job = store.create_job("build_map", 3).unwrap();
            job.state = "running".into();
            job.progress = 0.5;
            store.update_job(&job).unwrap();
            job
        };
        let store = Store::open(dir.path()).unwrap();
        let got = store.job(job.id).unwrap().unwrap();
        assert_eq!(got.state, "failed");
        assert!(got.message.contains("server stopped"), "{}", got.message);
        assert_eq!(got.progress, 0.5);
    }

    #[test]
    fn what_a_full_disk_holds_back_is_shown_and_written_when_space_returns() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let mut job = store.create_job("build_map", 1).unwrap();
        job.state = "running".into();
        store.update_job(&job).unwrap();
        let recording = store.create_recording("left", None).unwrap();
        // As Store::open leaves them when it cannot write (a full disk).
        store.left_over_jobs.lock().unwrap().push(job.id);
        store.pending().insert(
            recording,
            PendingStop {
                state: "interrupted",
                at: 1.0,
                note: None,
            },
        );
        assert_eq!(store.job(job.id).unwrap().unwrap().state, "failed");
        assert_eq!(
            store.recording(recording).unwrap().unwrap().public.state,
            "interrupted"
        );
        assert_eq!(store.flush_pending(), 0);
        assert!(store.left_over_jobs.lock().unwrap().is_empty());
        drop(store);
        let reopened = Store::open(dir.path()).unwrap();
        assert_eq!(reopened.job(job.id).unwrap().unwrap().state, "failed");
        assert_eq!(
            reopened.recording(recording).unwrap().unwrap().public.state,
            "interrupted"
        );
    }

    #[test]
    fn concurrent_goals_get_their_own_ids_and_a_failed_write_keeps_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let store = std::sync::Arc::new(Store::open(dir.path()).unwrap());
        let goal = GoalInfo {
            id: 0,
            map: 1,
            name: "g".into(),
            frame: 0,
            click: [1, 2],
            pixels: 1,
            bbox: [1, 2, 1, 2],
            region: "disc".into(),
            reachable_nodes: 0,
            created_at: 0.0,
        };
        // No map 1: insert without the foreign key (goals of a map that exists in real use).
        store.conn().execute_batch("PRAGMA foreign_keys = OFF").unwrap();
        let ids: Vec<i64> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..8)
                .map(|_| {
                    let (store, goal) = (store.clone(), goal.clone());
                    scope.spawn(move || store.insert_goal(&goal, |_| Ok::<(), String>(())).unwrap().id)
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let unique: std::collections::BTreeSet<i64> = ids.iter().copied().collect();
        assert_eq!(unique.len(), 8, "{ids:?}");
        let failed = store.insert_goal(&goal, |_| Err("disk full".to_string()));
        assert!(matches!(failed, Err(InsertError::Write(_))));
        assert_eq!(store.goals(None).unwrap().len(), 8, "the failed goal left no row");
    }

    #[test]
    fn settings_default_until_stored() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let defaults = Settings {
            record_distance: 0.3,
            record_angle_degrees: 15.0,
            max_linear: 0.5,
            max_angular: 1.0,
            goal_tolerance: 0.8,
            controller: mnav_protocol::api::NavController::PixelReact,
            lease_timeout_seconds: 30.0,
            matcher: mnav_protocol::api::MapMatcher::Rgbd,
        };
        assert_eq!(store.settings(&defaults).unwrap(), defaults);
        let changed = Settings {
            max_linear: 0.2,
            matcher: mnav_protocol::api::MapMatcher::Oracle,
            ..defaults.clone()
        };
        store.put_settings(&changed).unwrap();
        assert_eq!(store.settings(&defaults).unwrap(), changed);
        // Settings stored before the matcher setting existed read with its default.
        store
            .conn()
            .execute(
                "UPDATE settings SET value = ?1 WHERE key = 'settings'",
                [r#"{"record_distance":0.3,"record_angle_degrees":15.0,"max_linear":0.5,"max_angular":1.0,"goal_tolerance":0.8,"controller":"pixelreact","lease_timeout_seconds":30.0}"#],
            )
            .unwrap();
        assert_eq!(store.settings(&defaults).unwrap(), defaults);
    }

    #[test]
    fn a_version_1_database_gains_the_note_column() {
        let dir = tempfile::tempdir().unwrap();
        {
            let db = Connection::open(dir.path().join("mast3r-nav.sqlite3")).unwrap();
            db.execute_batch(&SCHEMA.replace(",\n    note TEXT", "")).unwrap();
            db.execute_batch(
                "PRAGMA user_version = 1;
                 INSERT INTO recordings (name, state, started_at) VALUES ('old', 'stopped', 1.0);",
            )
            .unwrap();
        }
        let store = Store::open(dir.path()).unwrap();
        let old = store.recording(1).unwrap().unwrap();
        assert_eq!((old.public.name.as_str(), old.public.note.clone()), ("old", None));
        let id = store.create_recording("new", None).unwrap();
        store.stop_recording(id, Some("disk full")).unwrap();
        assert_eq!(
            store.recording(id).unwrap().unwrap().public.note.as_deref(),
            Some("disk full")
        );
    }

    #[test]
    fn a_newer_schema_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        drop(Store::open(dir.path()).unwrap());
        let db = Connection::open(dir.path().join("mast3r-nav.sqlite3")).unwrap();
        db.execute_batch("PRAGMA user_version = 99").unwrap();
        drop(db);
        let e = Store::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("newer"), "{e}");
    }
}

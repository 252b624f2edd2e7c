//! A harness that runs a real learner and real actor processes (the `comix-e2e` binary) on
//! loopback, in a temp directory, and reads what they leave behind. Every wait is bounded;
//! [`Harness`] kills whatever is still running when it is dropped.

use std::collections::BTreeMap;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Map, Value};

/// A tiny distributed config: 2-agent Switch, small nets, fast cadences, no budget stop.
pub const TINY: &str = r#"
name = "e2e"
seed = 1
[env]
kind = "switch"
n_agents = 2
horizon = 20
[agent]
hidden = 16
coord_hidden = 16
mixer_hidden = 8
[train]
env_steps = 1000000000
n_envs = 2
log_every = 5
checkpoint_every = 20

[train.replay]
batch_size = 8
chunk_len = 2
capacity = 2000
warmup_steps = 100
ratio = 0.05
[eval]
every_episodes = 0
episodes = 3
[cluster]
weights_every = 1
system_log_ms = 200
step_deadline_ms = 200
max_policy_lag = 1000
"#;

/// One spawned process and its log file.
pub struct Proc {
    /// The running process.
    pub child: Child,
    /// The file that takes its stdout and stderr.
    pub log: PathBuf,
}

/// A learner and its actors as `comix-e2e` processes sharing one temp directory, config and
/// loopback endpoint; the processes still running are killed when it is dropped.
pub struct Harness {
    /// Working directory of every process: the config, the logs and `runs/`; removed on drop.
    pub dir: tempfile::TempDir,
    /// The `comix-e2e` binary every process runs.
    pub exe: PathBuf,
    /// The learner's endpoint, `tcp/127.0.0.1:PORT` on a free port.
    pub endpoint: String,
    /// The config file, `<dir>/tiny.toml`.
    pub config: PathBuf,
    /// Run name (`e2e`, the name in [`TINY`]); the run directory is `<dir>/runs/<run>`.
    pub run: String,
    /// The learner process, once started and until killed.
    pub learner: Option<Proc>,
    /// Actor processes by actor id.
    pub actors: BTreeMap<u32, Proc>,
    restarts: u32,
}

/// A free loopback port (bound and released; good enough for a test).
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("bind a loopback port")
}

impl Harness {
    /// Write `config_text` into a fresh temp directory and pick a free loopback port for
    /// the learner; starts nothing.
    pub fn new(exe: &Path, config_text: &str) -> Self {
        let dir = tempfile::tempdir().expect("temp dir");
        let config = dir.path().join("tiny.toml");
        std::fs::write(&config, config_text).expect("write config");
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        Self {
            dir,
            exe: exe.to_path_buf(),
            endpoint,
            config,
            run: "e2e".into(),
            learner: None,
            actors: BTreeMap::new(),
            restarts: 0,
        }
    }

    /// `<dir>/runs/<run>`: where the learner writes metrics.jsonl, checkpoints and summary.
    pub fn run_dir(&self) -> PathBuf {
        self.dir.path().join("runs").join(&self.run)
    }

    fn spawn(&self, args: &[&str], log: &Path) -> Child {
        let f = std::fs::File::create(log).expect("log file");
        let f2 = f.try_clone().expect("log file");
        Command::new(&self.exe)
            .args(args)
            .current_dir(self.dir.path())
            .env("RUST_LOG", "warn,actor=info,learner=info,comix_deploy=info")
            .stdin(Stdio::null())
            .stdout(f)
            .stderr(f2)
            .spawn()
            .expect("spawn comix-e2e")
    }

    /// Spawn the learner (`comix learner --listen <endpoint> --quiet`, plus `--resume` when
    /// `resume`), logging to `<dir>/learner-K.log`.
    pub fn start_learner(&mut self, resume: bool) {
        let log = self
            .dir
            .path()
            .join(format!("learner-{}.log", self.restarts));
        self.restarts += 1;
        let cfg = self.config.to_string_lossy().into_owned();
        let mut args = vec![
            "learner",
            "--config",
            &cfg,
            "--listen",
            &self.endpoint,
            "--quiet",
        ];
        if resume {
            args.push("--resume");
        }
        let child = self.spawn(&args, &log);
        self.learner = Some(Proc { child, log });
    }

    /// Spawn actor `id` connected to the learner's endpoint, logging to
    /// `<dir>/actor-<id>-K.log`; to restart one, `kill_actor(id)` first.
    pub fn start_actor(&mut self, id: u32) {
        self.start_actor_with(id, &[]);
    }

    /// [`Harness::start_actor`] with more arguments, e.g. `["--envs", "1"]`.
    pub fn start_actor_with(&mut self, id: u32, extra: &[&str]) {
        let n = self.actors.len() + usize::from(self.restarts as u16);
        let log = self.dir.path().join(format!("actor-{id}-{n}.log"));
        let cfg = self.config.to_string_lossy().into_owned();
        let id_s = id.to_string();
        let mut args = vec![
            "actor",
            "--config",
            &cfg,
            "--learner",
            &self.endpoint,
            "--id",
            &id_s,
        ];
        args.extend_from_slice(extra);
        let child = self.spawn(&args, &log);
        self.restarts += 1;
        self.actors.insert(id, Proc { child, log });
    }

    /// SIGKILL an actor (no clean shutdown) and reap it.
    pub fn kill_actor(&mut self, id: u32) -> Proc {
        let mut p = self.actors.remove(&id).expect("actor running");
        p.child.kill().expect("kill actor");
        p.child.wait().expect("reap actor");
        p
    }

    /// SIGKILL the learner (no clean shutdown) and reap it; nothing when none runs.
    pub fn kill_learner(&mut self) {
        if let Some(mut p) = self.learner.take() {
            p.child.kill().expect("kill learner");
            p.child.wait().expect("reap learner");
        }
    }

    /// Every record of the learner's metrics.jsonl.
    pub fn metrics(&self) -> Vec<Map<String, Value>> {
        let Ok(text) = std::fs::read_to_string(self.run_dir().join("metrics.jsonl")) else {
            return Vec::new();
        };
        text.lines()
            .filter_map(|l| match serde_json::from_str::<Value>(l) {
                Ok(Value::Object(m)) => Some(m),
                _ => None,
            })
            .collect()
    }

    /// The latest `system` record.
    pub fn last_system(&self) -> Option<Map<String, Value>> {
        self.metrics()
            .into_iter()
            .rev()
            .find(|m| m.get("kind").and_then(Value::as_str) == Some("system"))
    }

    /// A numeric field of the latest system record (0 when absent).
    pub fn system(&self, key: &str) -> f64 {
        self.last_system()
            .and_then(|m| m.get(key).and_then(Value::as_f64))
            .unwrap_or(0.0)
    }

    /// Poll `cond` every 100 ms until it holds or `timeout` passes.
    pub fn wait_until(&self, timeout: Duration, mut cond: impl FnMut(&Self) -> bool) -> bool {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if cond(self) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        cond(self)
    }

    /// What the process has logged so far (empty when the file cannot be read).
    pub fn log_of(p: &Proc) -> String {
        std::fs::read_to_string(&p.log).unwrap_or_default()
    }

    /// Is the process still running?
    pub fn running(p: &mut Proc) -> bool {
        matches!(p.child.try_wait(), Ok(None))
    }

    /// Wait (bounded) for every process to exit; returns their logs, actors by id.
    pub fn wait_all(&mut self, timeout: Duration) -> (String, BTreeMap<u32, String>) {
        let start = Instant::now();
        let mut learner_log = String::new();
        if let Some(p) = self.learner.as_mut() {
            while Self::running(p) && start.elapsed() < timeout {
                std::thread::sleep(Duration::from_millis(50));
            }
            learner_log = Self::log_of(p);
        }
        let mut logs = BTreeMap::new();
        for (id, p) in self.actors.iter_mut() {
            while Self::running(p) && start.elapsed() < timeout {
                std::thread::sleep(Duration::from_millis(50));
            }
            logs.insert(*id, Self::log_of(p));
        }
        (learner_log, logs)
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        if let Some(p) = self.learner.as_mut() {
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
        for p in self.actors.values_mut() {
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
    }
}

/// A test's own Zenoh session on the cluster's bus (a peer connected to the learner).
pub fn open_session(endpoint: &str) -> zenoh::Session {
    use zenoh::Wait;
    let mut c = zenoh::Config::default();
    for (k, v) in proto::bus::SessionSettings::member(endpoint).json5_pairs() {
        c.insert_json5(k, &v).expect("zenoh config");
    }
    zenoh::open(c).wait().expect("open zenoh session")
}

/// A router session listening on `endpoint`, where a test stands in for the learner.
pub fn open_router(endpoint: &str) -> zenoh::Session {
    use zenoh::Wait;
    let mut c = zenoh::Config::default();
    for (k, v) in proto::bus::SessionSettings::learner(endpoint).json5_pairs() {
        c.insert_json5(k, &v).expect("zenoh config");
    }
    zenoh::open(c).wait().expect("open zenoh router session")
}

/// Parse `key=value` numbers out of an actor's final summary line ("weights v7", …).
pub fn number_after(text: &str, marker: &str) -> Option<u64> {
    let pos = text.rfind(marker)? + marker.len();
    let digits: String = text[pos..]
        .chars()
        .take_while(|c| c.is_ascii_digit())
        .collect();
    digits.parse().ok()
}

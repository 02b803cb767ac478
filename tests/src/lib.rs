//! The harness of the cross-process tests (`tests/tests/*.rs`): the real `learner` and `actor`
//! binaries, started as child processes on loopback, watched through their logs and through the
//! metrics they publish on Zenoh.
//!
//! - **Binaries.** A test of this crate cannot name another package's binaries
//!   (`CARGO_BIN_EXE_*` is per package, and cargo builds binaries only for the integration
//!   tests of their own package), so [`bins`] finds them in the profile directory of the test
//!   executable (`target/release/deps/<test>` → `target/release/`) and, once per test process,
//!   first runs `cargo build [--release] --workspace --bins --locked` into that same target
//!   directory. Cargo decides what is stale (sources, the lock file, features), so a test never
//!   runs old binaries; when nothing changed it is a no-op of a fraction of a second (after
//!   `cargo test --release --workspace`, as `deploy/test.sh` runs, or `cargo build --release
//!   --workspace`: the same package selection resolves the same features). Set
//!   `BODYGUARD_TESTS_NO_BUILD=1` to use the binaries as they are; a missing one then fails the
//!   test with "run cargo build --release --workspace first".
//! - **Processes.** [`Proc`] starts each child in its own process group, keeps every line of its
//!   stdout and stderr, and on drop (a test's end or its panic) kills the whole group, so a
//!   learner's local actors go with it; a panicking test prints the tail of each child's log.
//! - **Metrics.** [`Watcher`] is a Zenoh client of its own that keeps every
//!   `metrics/learner` and `metrics/actor/<id>` report, with its arrival time.
//! - **One at a time.** The machine has two cores and every test trains: [`serial`] makes the
//!   tests of a binary take turns, whatever `--test-threads` says, so their timeouts hold.

use anyhow::{anyhow, bail, Context as _};
use proto::metrics::{ActorMetrics, LearnerMetrics};
use proto::session::{ConnectArgs, Role};
use std::collections::BTreeMap;
use std::io::{BufRead as _, BufReader, Read};
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};
use zenoh::Wait as _;

pub mod hosts;

// ---------------------------------------------------------------------------------------------
// Taking turns

/// Held for the whole of a test: the tests of one binary run one after another.
pub fn serial() -> MutexGuard<'static, ()> {
    static TURN: Mutex<()> = Mutex::new(());
    // A test that panicked while holding it poisons it; the next one may still run.
    TURN.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

// ---------------------------------------------------------------------------------------------
// The binaries

/// Where the `learner` and `actor` binaries are.
#[derive(Debug, Clone)]
pub struct Bins {
    pub learner: PathBuf,
    pub actor: PathBuf,
    /// This crate's `metrics_tap` (see `src/bin/metrics_tap.rs`).
    pub metrics_tap: PathBuf,
}

/// The binaries, built (once per test process) if cargo is at hand; see the module docs.
pub fn bins() -> &'static Bins {
    static BINS: OnceLock<Result<Bins, String>> = OnceLock::new();
    match BINS.get_or_init(|| locate_and_build().map_err(|e| format!("{e:#}"))) {
        Ok(bins) => bins,
        Err(e) => panic!("{e}"),
    }
}

fn locate_and_build() -> anyhow::Result<Bins> {
    let exe = std::env::current_exe().context("cannot locate the test executable")?;
    // target/<profile>/deps/<test>-<hash>
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .ok_or_else(|| anyhow!("test executable {} is not in a cargo target directory", exe.display()))?
        .to_path_buf();
    let bins = Bins {
        learner: profile_dir.join(format!("learner{}", std::env::consts::EXE_SUFFIX)),
        actor: profile_dir.join(format!("actor{}", std::env::consts::EXE_SUFFIX)),
        metrics_tap: profile_dir.join(format!("metrics_tap{}", std::env::consts::EXE_SUFFIX)),
    };
    if std::env::var_os("BODYGUARD_TESTS_NO_BUILD").is_none_or(|v| v.is_empty() || v == "0") {
        build(&profile_dir)?;
    }
    for bin in [&bins.learner, &bins.actor, &bins.metrics_tap] {
        if !bin.is_file() {
            bail!("no binary at {}: run cargo build --release --workspace first", bin.display());
        }
    }
    Ok(bins)
}

/// `cargo build` of both binaries into the target directory this test was built in.
fn build(profile_dir: &Path) -> anyhow::Result<()> {
    let target_dir =
        profile_dir.parent().ok_or_else(|| anyhow!("no target directory above {profile_dir:?}"))?;
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ sits in the workspace");
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let mut command = Command::new(&cargo);
    command
        .current_dir(workspace)
        // The whole workspace, as `cargo build --release --workspace` does: the same package
        // selection resolves the same features, so this reuses what that built.
        .args(["build", "--workspace", "--bins", "--locked"])
        .env("CARGO_TARGET_DIR", target_dir)
        .stdin(Stdio::null());
    // Cargo gives a test the variables of its own package (CARGO_MANIFEST_DIR, CARGO_PKG_*…).
    // Some build scripts of the dependencies (ring's) watch those: inherited, they would make
    // this build differ from a plain `cargo build` and rebuild half the dependency tree, back
    // and forth between the two.
    for (name, _) in std::env::vars_os() {
        let Some(name) = name.to_str() else { continue };
        if name.starts_with("CARGO_PKG_")
            || [
                "CARGO_MANIFEST_DIR",
                "CARGO_MANIFEST_PATH",
                "CARGO_CRATE_NAME",
                "CARGO_BIN_NAME",
                "CARGO_PRIMARY_PACKAGE",
                "CARGO_TARGET_TMPDIR",
                "CARGO_RUSTC_CURRENT_DIR",
                "OUT_DIR",
            ]
            .contains(&name)
        {
            command.env_remove(name);
        }
    }
    match profile_dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") => {}
        Some("release") => {
            command.arg("--release");
        }
        Some(other) => {
            command.args(["--profile", other]);
        }
        None => bail!("cannot tell the cargo profile of {}", profile_dir.display()),
    }
    let started = Instant::now();
    let output = match command.output() {
        Ok(output) => output,
        Err(e) => {
            eprintln!("harness: cannot run {cargo:?} ({e}); using the binaries as they are");
            return Ok(());
        }
    };
    if !output.status.success() {
        bail!(
            "cargo build of the learner and actor binaries failed ({}); run cargo build --release --workspace first:\n{}",
            output.status,
            String::from_utf8_lossy(&output.stderr)
        );
    }
    eprintln!("harness: binaries up to date ({:.1} s)", started.elapsed().as_secs_f64());
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Ports, directories, configs

/// A TCP port on loopback that nothing listens on right now.
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind an ephemeral port");
    listener.local_addr().expect("its address").port()
}

/// The Zenoh endpoint of `port` on loopback.
pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A scratch directory, removed when dropped unless the test is panicking (then kept, and
/// named, for the post-mortem).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(name: &str) -> TempDir {
        let path = std::env::temp_dir().join(format!("bodyguard-tests-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).expect("create the test's directory");
        TempDir(path)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    pub fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }

    /// Writes `text` to `name` here and returns its path.
    pub fn write(&self, name: &str, text: &str) -> PathBuf {
        let path = self.join(name);
        std::fs::write(&path, text).expect("write a test file");
        path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("harness: kept {} for inspection", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A small, fast run (like `configs/small.toml`, but smaller: it tests plumbing, not
/// learning): one bodyguard, three bystanders, a short warm-up, small batches, frequent metrics and checkpoints, one libtorch thread.
pub fn small_config(run: &str, episodes: u64) -> String {
    small_config_with(run, episodes, 3)
}

/// [`small_config`] with `bystanders` bystanders (all of them observed): another scenario, so
/// another fingerprint, when it is not 3.
pub fn small_config_with(run: &str, episodes: u64, bystanders: usize) -> String {
    format!(
        r#"[run]
name = "{run}"
seed = 7
episodes = {episodes}

[scenario]
bodyguards = 1
bystanders = {bystanders}

[scenario.observation]
nearest_bystanders = {bystanders}

[scenario.reward]
ring_min = 0.0
ring_max = 0.5

[maddpg]
warmup_transitions = 1024
batch_size = 128
env_steps_per_round = 25

[actor]
envs = 4
batch_steps = 8
metrics_every_secs = 0.2

[learner]
metrics_every_secs = 0.2
checkpoint_every_rounds = 50
log_every_episodes = 100
threads = 1
"#
    )
}

/// Transitions per batch an actor of [`small_config`] publishes (`envs × batch_steps`).
pub const SMALL_BATCH: u64 = 4 * 8;

/// The `rounds` and `episodes` a checkpoint holds, read from its safetensors header alone
/// (8 bytes of header length, then a JSON header whose `__metadata__` holds the counters), as
/// any safetensors reader would.
pub fn checkpoint_counters(path: &Path) -> anyhow::Result<(u64, u64)> {
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut size = [0u8; 8];
    file.read_exact(&mut size)?;
    let size = u64::from_le_bytes(size);
    anyhow::ensure!(size < 1 << 28, "{}: not a safetensors file", path.display());
    let mut header = vec![0u8; size as usize];
    file.read_exact(&mut header)?;
    let header: serde_json::Value = serde_json::from_slice(&header)?;
    let number = |key: &str| -> anyhow::Result<u64> {
        header["__metadata__"][key]
            .as_str()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| anyhow!("{}: no {key} in its metadata", path.display()))
    };
    Ok((number("rounds")?, number("episodes")?))
}

// ---------------------------------------------------------------------------------------------
// Child processes

/// What a child wrote, line by line, and whether it has ended.
struct Output {
    lines: Vec<String>,
    /// Reader threads still running (stdout and stderr).
    open: usize,
}

/// A child process of a test, in its own process group, killed with its group when dropped.
pub struct Proc {
    pub name: String,
    child: Child,
    status: Option<ExitStatus>,
    output: Arc<(Mutex<Output>, Condvar)>,
}

/// The log filter every child runs with (the binaries' default, pinned so that a developer's
/// `RUST_LOG` does not change the lines the tests count).
const LOG_FILTER: &str = "info,zenoh=error,zenoh_transport=error,zenoh_link_tcp=error,zenoh_transport::unicast::establishment::accept=debug";

impl Proc {
    /// Starts `program args` with `env` set; the Zenoh credentials variables are cleared unless
    /// `env` sets them.
    pub fn spawn(name: &str, program: &Path, args: &[&str], env: &[(&str, &str)]) -> Proc {
        let mut command = Command::new(program);
        command
            .args(args)
            .env_remove(proto::session::USER_ENV)
            .env_remove(proto::session::PASSWORD_ENV)
            .env("RUST_LOG", LOG_FILTER)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .process_group(0);
        for (k, v) in env {
            command.env(k, v);
        }
        let mut child =
            command.spawn().unwrap_or_else(|e| panic!("cannot start {name} ({}): {e}", program.display()));
        let output = Arc::new((Mutex::new(Output { lines: Vec::new(), open: 2 }), Condvar::new()));
        let stdout = child.stdout.take().expect("piped");
        let stderr = child.stderr.take().expect("piped");
        for stream in [Box::new(stdout) as Box<dyn Read + Send>, Box::new(stderr)] {
            let output = Arc::clone(&output);
            std::thread::spawn(move || {
                let mut reader = BufReader::new(stream);
                let mut line = Vec::new();
                // Until the pipe closes; bytes that are not UTF-8 are kept, replaced.
                while reader.read_until(b'\n', &mut line).is_ok_and(|n| n > 0) {
                    let text = String::from_utf8_lossy(&line).trim_end_matches(['\n', '\r']).to_string();
                    line.clear();
                    let (lock, changed) = &*output;
                    lock.lock().expect("output lock").lines.push(text);
                    changed.notify_all();
                }
                let (lock, changed) = &*output;
                lock.lock().expect("output lock").open -= 1;
                changed.notify_all();
            });
        }
        Proc { name: name.into(), child, status: None, output }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Every line written so far (stdout and stderr interleaved as they came).
    pub fn lines(&self) -> Vec<String> {
        self.output.0.lock().expect("output lock").lines.clone()
    }

    /// Lines written so far that contain `needle`.
    pub fn lines_with(&self, needle: &str) -> Vec<String> {
        self.lines().into_iter().filter(|l| l.contains(needle)).collect()
    }

    /// Waits until `count` lines containing `needle` have been written; returns them.
    pub fn wait_for_lines(&self, needle: &str, count: usize, timeout: Duration) -> Vec<String> {
        let deadline = Instant::now() + timeout;
        let (lock, changed) = &*self.output;
        let mut output = lock.lock().expect("output lock");
        loop {
            let found: Vec<String> = output.lines.iter().filter(|l| l.contains(needle)).cloned().collect();
            if found.len() >= count {
                return found;
            }
            let now = Instant::now();
            if now >= deadline || output.open == 0 {
                let ended = if output.open == 0 { " (its output has ended)" } else { "" };
                drop(output);
                panic!(
                    "{}: {count} line(s) containing {needle:?} expected within {timeout:?}, found {}{ended}\n{}",
                    self.name,
                    found.len(),
                    self.tail(40)
                );
            }
            output = changed.wait_timeout(output, deadline - now).expect("output lock").0;
        }
    }

    /// Waits for the first line containing `needle`.
    pub fn wait_for_line(&self, needle: &str, timeout: Duration) -> String {
        self.wait_for_lines(needle, 1, timeout).remove(0)
    }

    /// Its exit status, if it has ended.
    pub fn try_status(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().expect("poll a child");
        }
        self.status
    }

    /// Waits for it to end (panicking, after killing it, past `timeout`) and for its output.
    pub fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        while self.try_status().is_none() {
            if Instant::now() >= deadline {
                let tail = self.tail(40);
                self.kill_group();
                panic!("{} did not exit within {timeout:?}\n{tail}", self.name);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        // The pipes close when the process (and any child holding them) is gone.
        let (lock, changed) = &*self.output;
        let mut output = lock.lock().expect("output lock");
        let grace = Instant::now() + Duration::from_secs(2);
        while output.open > 0 && Instant::now() < grace {
            output = changed.wait_timeout(output, Duration::from_millis(50)).expect("output lock").0;
        }
        self.status.expect("ended")
    }

    /// `kill -9` of this process alone (not its group).
    pub fn kill9(&mut self) {
        signal(self.pid(), 9);
        self.wait_exit(Duration::from_secs(10));
    }

    /// Sends `signal` (e.g. 2 for SIGINT) to this process alone.
    pub fn signal(&self, sig: i32) {
        signal(self.pid(), sig);
    }

    /// SIGKILL to its whole process group (it and whatever it started), then reaps it.
    fn kill_group(&mut self) {
        let pid = self.pid() as i32;
        // SAFETY: kill(2) with a negative pid signals a process group; no memory is involved.
        unsafe { kill(-pid, 9) };
        let _ = self.child.kill();
        self.status = self.child.wait().ok();
    }

    /// The last `n` lines, for failure messages.
    pub fn tail(&self, n: usize) -> String {
        let lines = self.lines();
        let from = lines.len().saturating_sub(n);
        let mut text =
            format!("--- last {} of {} lines of {} ---\n", lines.len() - from, lines.len(), self.name);
        for line in &lines[from..] {
            text.push_str(line);
            text.push('\n');
        }
        text
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // Even a child that exited may have left children of its own in its group.
        self.kill_group();
        if std::thread::panicking() {
            eprintln!("{}", self.tail(60));
        }
    }
}

extern "C" {
    fn kill(pid: i32, sig: i32) -> i32;
}

/// Sends `sig` to the process `pid`.
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) takes two integers and touches no memory of ours.
    let rc = unsafe { kill(pid as i32, sig) };
    assert_eq!(rc, 0, "kill -{sig} {pid} failed");
}

/// `learner train` with the given arguments besides `train`.
pub fn learner(name: &str, args: &[&str]) -> Proc {
    learner_with_env(name, args, &[])
}

pub fn learner_with_env(name: &str, args: &[&str], env: &[(&str, &str)]) -> Proc {
    let mut all = vec!["train"];
    all.extend_from_slice(args);
    Proc::spawn(name, &bins().learner, &all, env)
}

/// `actor run --config CONFIG --id ID --connect ENDPOINT`.
pub fn actor(id: &str, config: &Path, endpoint: &str, env: &[(&str, &str)]) -> Proc {
    let config = config.to_str().expect("UTF-8 path");
    Proc::spawn(
        &format!("actor {id}"),
        &bins().actor,
        &["run", "--config", config, "--id", id, "--connect", endpoint],
        env,
    )
}

/// The `pid=` field of a `started local actor actor=<id> pid=<pid>` line.
pub fn pid_field(line: &str) -> u32 {
    let field = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("pid="))
        .unwrap_or_else(|| panic!("no pid= in {line:?}"));
    field.trim_matches('"').parse().unwrap_or_else(|_| panic!("bad pid in {line:?}"))
}

// ---------------------------------------------------------------------------------------------
// Zenoh clients of the test itself

/// A client configuration for `endpoint`, as an actor's (multicast scouting off), with
/// `credentials` (user, password) if given. `connect_timeout`: `None` waits and retries for as
/// long as it takes (the actors' setting); `Some` gives up, failing `open`, past it.
pub fn client_config(
    endpoint: &str,
    credentials: Option<(&str, &str)>,
    connect_timeout: Option<Duration>,
) -> zenoh::Config {
    let args = ConnectArgs { connect: vec![endpoint.to_string()], ..Default::default() };
    let mut config = args.zenoh_config(Role::Actor).expect("a client config");
    let mut set = |key: &str, value: String| {
        config.insert_json5(key, &value).unwrap_or_else(|e| panic!("zenoh config {key} = {value}: {e}"))
    };
    // Whatever the test process's environment says, only these credentials are used.
    match credentials {
        Some((user, password)) => {
            set("transport/auth/usrpwd/user", serde_json::to_string(user).unwrap());
            set("transport/auth/usrpwd/password", serde_json::to_string(password).unwrap());
        }
        None => {
            set("transport/auth/usrpwd/user", "null".into());
            set("transport/auth/usrpwd/password", "null".into());
        }
    }
    if let Some(timeout) = connect_timeout {
        set("connect/timeout_ms", timeout.as_millis().to_string());
        set("connect/exit_on_failure", "true".into());
    }
    config
}

/// Opens a client session (blocking until it reaches the router when it has no timeout).
pub fn open(config: zenoh::Config) -> zenoh::Result<zenoh::Session> {
    zenoh::open(config).wait()
}

/// An actor at work for a learner: `running`, or `waiting-for-credit` when the report caught
/// it held back by the learner's rate limit (most reports do: the learner sets the pace).
pub fn working(m: &ActorMetrics) -> bool {
    matches!(m.state.as_str(), "running" | "waiting-for-credit")
}

/// One report and when it arrived.
#[derive(Debug, Clone)]
pub struct Seen<M> {
    pub at: Instant,
    pub report: M,
}

#[derive(Default)]
struct Reports {
    learner: Vec<Seen<LearnerMetrics>>,
    actors: BTreeMap<String, Vec<Seen<ActorMetrics>>>,
    unreadable: u64,
}

/// Every metrics report of a run, as a Zenoh client of the test sees them.
pub struct Watcher {
    reports: Arc<(Mutex<Reports>, Condvar)>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    pub session: zenoh::Session,
}

impl Watcher {
    /// Subscribes to `bodyguard/<run>/metrics/**` through `endpoint` (blocks until connected).
    pub fn new(run: &str, endpoint: &str) -> Watcher {
        Watcher::with_config(run, client_config(endpoint, None, None))
    }

    pub fn with_config(run: &str, config: zenoh::Config) -> Watcher {
        let session = open(config).expect("the watcher's Zenoh session");
        let keys = proto::keys::Keys::new(run);
        let reports: Arc<(Mutex<Reports>, Condvar)> = Arc::default();
        let subscriber = {
            let (reports, keys) = (Arc::clone(&reports), keys.clone());
            let learner_key = keys.learner_metrics();
            session
                .declare_subscriber(keys.all_metrics())
                .callback(move |sample| {
                    let key = sample.key_expr().as_str();
                    let bytes = sample.payload().to_bytes();
                    let (lock, changed) = &*reports;
                    let mut r = lock.lock().expect("reports lock");
                    let at = Instant::now();
                    if key == learner_key {
                        match serde_json::from_slice::<LearnerMetrics>(&bytes) {
                            Ok(report) => r.learner.push(Seen { at, report }),
                            Err(_) => r.unreadable += 1,
                        }
                    } else if let Some(id) = keys.actor_of(key) {
                        match serde_json::from_slice::<ActorMetrics>(&bytes) {
                            Ok(report) => {
                                r.actors.entry(id.to_string()).or_default().push(Seen { at, report })
                            }
                            Err(_) => r.unreadable += 1,
                        }
                    }
                    changed.notify_all();
                })
                .wait()
                .expect("subscribe to the metrics")
        };
        Watcher { reports, _subscriber: subscriber, session }
    }

    /// Every learner report so far.
    pub fn learner(&self) -> Vec<Seen<LearnerMetrics>> {
        self.reports.0.lock().expect("reports lock").learner.clone()
    }

    /// The newest learner report.
    pub fn last_learner(&self) -> Option<LearnerMetrics> {
        self.reports.0.lock().expect("reports lock").learner.last().map(|s| s.report.clone())
    }

    /// Every report of actor `id` so far.
    pub fn actor(&self, id: &str) -> Vec<Seen<ActorMetrics>> {
        self.reports.0.lock().expect("reports lock").actors.get(id).cloned().unwrap_or_default()
    }

    /// The ids of every actor that reported.
    pub fn actor_ids(&self) -> Vec<String> {
        self.reports.0.lock().expect("reports lock").actors.keys().cloned().collect()
    }

    /// Reports that were not the JSON their key promises.
    pub fn unreadable(&self) -> u64 {
        self.reports.0.lock().expect("reports lock").unreadable
    }

    /// Waits for a learner report that satisfies `ok`; returns it. `what` names the wait.
    pub fn wait_learner(
        &self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&LearnerMetrics) -> bool,
    ) -> LearnerMetrics {
        self.wait(what, timeout, |r| r.learner.iter().find(|s| ok(&s.report)).map(|s| s.report.clone()))
    }

    /// Waits for a learner report that arrived after `after` and satisfies `ok`.
    pub fn wait_learner_after(
        &self,
        after: Instant,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&LearnerMetrics) -> bool,
    ) -> Seen<LearnerMetrics> {
        self.wait(what, timeout, |r| r.learner.iter().find(|s| s.at > after && ok(&s.report)).cloned())
    }

    /// Waits for a report of actor `id` (with its arrival time) that satisfies `ok`.
    pub fn wait_actor(
        &self,
        id: &str,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&Seen<ActorMetrics>) -> bool,
    ) -> Seen<ActorMetrics> {
        self.wait(what, timeout, |r| r.actors.get(id)?.iter().find(|s| ok(s)).cloned())
    }

    fn wait<T>(&self, what: &str, timeout: Duration, found: impl Fn(&Reports) -> Option<T>) -> T {
        let deadline = Instant::now() + timeout;
        let (lock, changed) = &*self.reports;
        let mut reports = lock.lock().expect("reports lock");
        loop {
            if let Some(t) = found(&reports) {
                return t;
            }
            let now = Instant::now();
            if now >= deadline {
                let last = reports.learner.last().map(|s| format!("{:?}", s.report));
                let actors: Vec<String> = reports
                    .actors
                    .iter()
                    .map(|(id, seen)| format!("{id}: {:?}", seen.last().map(|s| &s.report)))
                    .collect();
                drop(reports);
                panic!(
                    "waited {timeout:?} for {what}, in vain.\nlast learner report: {}\nlast actor reports:\n  {}",
                    last.unwrap_or_else(|| "none".into()),
                    actors.join("\n  ")
                );
            }
            reports = changed.wait_timeout(reports, deadline - now).expect("reports lock").0;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Speaking the protocol, as a peer of the test

/// Puts `payload` on `key` so that no queue on the way drops it: a test that counts what the
/// other side rejected must know that everything it sent arrived. (Zenoh's default for a put
/// is `CongestionControl::Drop`, which a busy CI machine does exercise: a forged credit sent
/// right after forged weights was once lost on its way to one actor.)
pub fn deliver(session: &zenoh::Session, key: impl Into<String>, payload: Vec<u8>) {
    session
        .put(key.into(), payload)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .expect("a Zenoh put");
}

/// The ids in the liveliness tokens of every learner of `run` that `session` can see.
pub fn learner_ids(session: &zenoh::Session, run: &str) -> Vec<u64> {
    let keys = proto::keys::Keys::new(run);
    let replies = session
        .liveliness()
        .get(keys.all_learners_alive())
        .timeout(Duration::from_secs(5))
        .wait()
        .expect("a liveliness query");
    let mut ids = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            ids.extend(keys.learner_of(sample.key_expr().as_str()));
        }
    }
    ids
}

/// Says `hello` on `run`'s `hello` queryable: the welcome, or the refusal's text (or "no
/// answer").
pub fn say_hello(
    session: &zenoh::Session,
    run: &str,
    fingerprint: u64,
    hello: &proto::wire::Hello,
) -> Result<proto::wire::Welcome, String> {
    let key = proto::keys::Keys::new(run).hello();
    let payload = proto::envelope::encode(hello, fingerprint);
    ask(session, &key, payload, fingerprint)
}

/// Asks `run`'s `weights/latest` with `request`: the weights, or the refusal's text.
pub fn fetch_weights(
    session: &zenoh::Session,
    run: &str,
    fingerprint: u64,
    request: &proto::wire::WeightsRequest,
) -> Result<proto::wire::WeightsUpdate, String> {
    let key = proto::keys::Keys::new(run).latest_weights();
    ask(session, &key, proto::envelope::encode(request, fingerprint), fingerprint)
}

fn ask<M: proto::envelope::Message>(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    fingerprint: u64,
) -> Result<M, String> {
    let replies =
        session.get(key).payload(payload).timeout(Duration::from_secs(5)).wait().expect("a Zenoh query");
    let reply = replies.recv().map_err(|_| "no answer".to_string())?;
    match reply.result() {
        Ok(sample) => proto::envelope::decode(&sample.payload().to_bytes(), fingerprint)
            .map_err(|e| format!("an answer that does not decode: {e}")),
        Err(refusal) => Err(String::from_utf8_lossy(&refusal.payload().to_bytes()).into_owned()),
    }
}

/// Lines of `lines` that say a message was dropped (or refused) and name `reason` as the one
/// whose further occurrences are counted, not logged, and contain `also`.
pub fn logged_reason(lines: &[String], reason: &str, also: &str) -> usize {
    let needle = format!("(further {reason} ");
    lines.iter().filter(|l| l.contains(&needle) && l.contains(also)).count()
}

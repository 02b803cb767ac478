//! `learner train --local-actors N`: starts N `actor` processes on this machine and keeps them
//! running. A crashed actor is restarted after a backoff that doubles with each crash (capped),
//! and every restart is logged and counted in the learner's metrics.
//!
//! A local actor dies with the learner that started it, however the learner ends (`kill -9`
//! included): the kernel sends it SIGTERM when its parent goes (Linux `PR_SET_PDEATHSIG`), so a
//! resumed learner never finds an orphan working under one of its ids. Actors started by hand
//! are not tied to any learner and wait for one to come back.

use anyhow::Context as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const FIRST_BACKOFF: Duration = Duration::from_millis(500);
const MAX_BACKOFF: Duration = Duration::from_secs(30);
const POLL: Duration = Duration::from_millis(100);

/// The `actor` binary that sits next to this one (both come from the same `cargo build`).
pub fn sibling_actor_binary() -> anyhow::Result<PathBuf> {
    let me = std::env::current_exe().context("cannot locate the learner binary")?;
    let actor = me.with_file_name(format!("actor{}", std::env::consts::EXE_SUFFIX));
    anyhow::ensure!(
        actor.is_file(),
        "no actor binary next to the learner at {} (build both: cargo build --release)",
        actor.display()
    );
    Ok(actor)
}

struct Slot {
    id: String,
    child: Option<Child>,
    crashes: u32,
    next_start: Instant,
}

/// Keeps local actors alive until dropped or shut down.
pub struct Supervisor {
    stop: Arc<AtomicBool>,
    restarts: Arc<AtomicU64>,
    slots: Arc<Mutex<Vec<Slot>>>,
    thread: Option<JoinHandle<()>>,
}

impl Supervisor {
    /// Starts `ids.len()` actors: `binary` with the arguments `args(id, starts)` returns
    /// (`starts` counts this actor's previous starts, so a restart can vary its seed).
    pub fn start(
        binary: &Path,
        ids: Vec<String>,
        args: impl Fn(&str, u32) -> Vec<String> + Send + 'static,
    ) -> anyhow::Result<Supervisor> {
        let slots: Vec<Slot> = ids
            .into_iter()
            .map(|id| Slot { id, child: None, crashes: 0, next_start: Instant::now() })
            .collect();
        let slots = Arc::new(Mutex::new(slots));
        let (stop, restarts) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
        let thread = {
            let (slots, stop, restarts, binary) =
                (Arc::clone(&slots), Arc::clone(&stop), Arc::clone(&restarts), binary.to_path_buf());
            std::thread::Builder::new().name("supervisor".into()).spawn(move || {
                while !stop.load(Ordering::SeqCst) {
                    for slot in slots.lock().expect("supervisor lock").iter_mut() {
                        tend(slot, &binary, &args, &restarts);
                    }
                    std::thread::sleep(POLL);
                }
            })?
        };
        Ok(Supervisor { stop, restarts, slots, thread: Some(thread) })
    }

    /// Actor restarts after a crash so far.
    pub fn restarts(&self) -> u64 {
        self.restarts.load(Ordering::SeqCst)
    }

    /// The process ids of the running actors (for tests that kill one).
    pub fn pids(&self) -> Vec<(String, u32)> {
        let slots = self.slots.lock().expect("supervisor lock");
        slots.iter().filter_map(|s| s.child.as_ref().map(|c| (s.id.clone(), c.id()))).collect()
    }

    /// Stops supervising and ends every actor.
    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        for slot in self.slots.lock().expect("supervisor lock").iter_mut() {
            if let Some(mut child) = slot.child.take() {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Starts a slot's actor when due, and notices when it has exited.
fn tend(slot: &mut Slot, binary: &Path, args: &dyn Fn(&str, u32) -> Vec<String>, restarts: &AtomicU64) {
    if let Some(child) = slot.child.as_mut() {
        match child.try_wait() {
            Ok(None) => return,
            Ok(Some(status)) if status.success() => {
                // A clean exit means the learner told it training is over: nothing to restart.
                slot.child = None;
                slot.next_start = Instant::now() + Duration::from_secs(u64::MAX / 4);
                return;
            }
            Ok(Some(status)) => {
                let backoff = (FIRST_BACKOFF * 2u32.pow(slot.crashes.min(6))).min(MAX_BACKOFF);
                slot.crashes += 1;
                tracing::warn!(actor = %slot.id, %status, "actor exited; restarting in {:.1} s (restart {})", backoff.as_secs_f64(), slot.crashes);
                restarts.fetch_add(1, Ordering::SeqCst);
                slot.child = None;
                slot.next_start = Instant::now() + backoff;
                return;
            }
            Err(e) => {
                tracing::warn!(actor = %slot.id, "cannot poll the actor: {e}");
                return;
            }
        }
    }
    if Instant::now() < slot.next_start {
        return;
    }
    let mut command = Command::new(binary);
    command.args(args(&slot.id, slot.crashes)).stdin(Stdio::null());
    die_with_this_process(&mut command);
    match command.spawn() {
        Ok(child) => {
            tracing::info!(actor = %slot.id, pid = child.id(), "started local actor");
            slot.child = Some(child);
        }
        Err(e) => {
            tracing::error!(actor = %slot.id, "cannot start {}: {e}", binary.display());
            slot.next_start = Instant::now() + MAX_BACKOFF;
        }
    }
}

/// Has the kernel end `command`'s process (SIGTERM) when this one dies. The signal follows the
/// thread that started the child, here the supervisor's, which lives as long as the learner.
#[cfg(target_os = "linux")]
fn die_with_this_process(command: &mut Command) {
    use std::os::unix::process::CommandExt as _;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: between fork and exec only async-signal-safe calls: prctl(2) and getppid(2).
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The learner died before the prctl took hold: the child must not outlive it.
            if libc::getppid() != parent {
                return Err(std::io::Error::other("the learner is gone"));
            }
            Ok(())
        });
    }
}

/// Elsewhere the learner kills its actors when it stops, but not when it is killed.
#[cfg(not(target_os = "linux"))]
fn die_with_this_process(_command: &mut Command) {}

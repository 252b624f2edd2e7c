//! `comix learner`, `comix actor`, and the one-command local cluster (`comix train --actors N`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use actor::node::ActorOptions;
use anyhow::Context;
use learner::node::NodeOptions;
use tracing::{info, warn};

use crate::cli::{ActorArgs, LearnerArgs, TrainArgs};
use crate::cmd::common::{print_run_report, stop_flag};
use crate::cmd::security;

fn endpoint_or(cfg_endpoint: &str, given: Option<&String>) -> anyhow::Result<String> {
    let e = given.cloned().unwrap_or_else(|| cfg_endpoint.to_string());
    proto::bus::validate_endpoint(&e)
        .map_err(|m| anyhow::anyhow!(m))
        .context("bad endpoint")?;
    Ok(e)
}

pub(crate) fn run_learner(args: LearnerArgs) -> anyhow::Result<()> {
    let config = crate::load_config(args.cfg.config.as_deref(), &args.cfg.set)?;
    cluster_algo(&config)?;
    let listen = endpoint_or(&config.cluster.learner_endpoint, args.listen.as_ref())?;
    let run_dir = args.runs.join(&config.name);
    let stop = stop_flag()?;
    // Held until this learner ends: a second one on this run fails here, before it clears or
    // writes anything.
    let _lock = learner::core::RunLock::acquire(&run_dir)?;
    let held = run_dir.join(learner::checkpoint::CHECKPOINT_FILE).exists();
    let resume = args.resume || (args.auto_resume && held);
    if !resume && held {
        anyhow::ensure!(
            args.overwrite,
            "{} already holds a run; use --resume to continue it, --overwrite to start over, or --set name=OTHER",
            run_dir.display()
        );
        learner::core::clear_run_outputs(&run_dir);
    }
    let run = proto::RunId::new(config.name.clone())?;
    let dir = security::secrets_dir(&args.security, &config.cluster.secrets);
    let security = security::learner(dir.as_deref(), &run, &listen, args.insecure)?;
    let opts = NodeOptions {
        run_dir: run_dir.clone(),
        listen,
        resume,
        progress: !args.quiet,
        security,
    };
    let summary = learner::node::run(&config, &opts, &stop)?;
    println!(
        "{}: learner done: {} env steps, {} updates, {} episodes in {:.1} s",
        config.name, summary.env_steps, summary.updates, summary.episodes, summary.wall_s
    );
    if let Some(ev) = &summary.final_eval {
        print_run_report(&config, &run_dir, ev);
    }
    println!("results: {}", run_dir.display());
    if summary.interrupted && stop.load(Ordering::Relaxed) {
        return Err(crate::Interrupted.into());
    }
    Ok(())
}

pub(crate) fn run_actor(args: ActorArgs) -> anyhow::Result<()> {
    let config = crate::load_config(args.cfg.config.as_deref(), &args.cfg.set)?;
    cluster_algo(&config)?;
    let learner = endpoint_or(&config.cluster.learner_endpoint, args.learner.as_ref())?;
    if let Some(e) = args.envs {
        let max = comix::config::MAX_ENVS;
        anyhow::ensure!(
            (1..=max).contains(&e),
            "--envs {e}: must be in 1..={max}, like train.n_envs"
        );
    }
    let dir = security::secrets_dir(&args.security, &config.cluster.secrets);
    let security = security::actor(dir.as_deref(), args.id, &learner)?;
    let stop = stop_flag()?;
    let opts = ActorOptions {
        id: args.id,
        learner,
        n_envs: args.envs,
        join_timeout: args.join_timeout.map(Duration::from_secs),
        security,
    };
    let s = actor::node::run(&config, &opts, &stop)?;
    println!(
        "actor {}: {} env steps, {} episodes, {} chunks, {} epochs, weights v{} ({} applied, {} rejected, {} of another learner), intents late {} missing {} bad {} dropped {}, bad control {} status {}, {} control of another learner, paced {} times ({} ran out, {:.1} s); {}",
        args.id,
        s.env_steps,
        s.episodes,
        s.chunks_sent,
        s.epochs,
        s.weights_version,
        s.weights_applied,
        s.weights_rejected,
        s.weights_foreign,
        s.inbox.late,
        s.inbox.missing,
        s.inbox.decode_errors,
        s.inbox.dropped,
        s.control_decode_errors,
        s.status_decode_errors,
        s.control_foreign,
        s.pace_waits,
        s.pace_timeouts,
        s.pace_wait_s,
        s.stop_reason
    );
    if stop.load(Ordering::Relaxed) {
        return Err(crate::Interrupted.into());
    }
    anyhow::ensure!(
        !s.lost_learner,
        "actor {}: {} within --join-timeout {}",
        args.id,
        s.stop_reason,
        args.join_timeout
            .map_or("(none)".into(), |t| format!("{t} s"))
    );
    Ok(())
}

/// The learner and actor processes run CoMix and the IC3Net baseline; ATOC trains with
/// `--local` so far. IC3Net sends one message per env step, so only one communication pass.
fn cluster_algo(cfg: &comix::config::Config) -> anyhow::Result<()> {
    use comix::config::Algo;
    anyhow::ensure!(
        cfg.agent.algo != Algo::Ic3net || cfg.ic3net.comm_passes == 1,
        "ic3net.comm_passes = {}: through the cluster IC3Net sends one message per env step (comm_passes = 1); more passes train with `comix train --local`",
        cfg.ic3net.comm_passes
    );
    Ok(())
}

/// The env rows actor `k` of `n_actors` hosts: CoMix's actors each host `train.n_envs` (the
/// config's), IC3Net's share the update's `train.n_envs` episodes, so that one version's
/// batches make one update.
fn actor_envs(cfg: &comix::config::Config, k: usize, n_actors: usize) -> Option<usize> {
    (cfg.agent.algo == comix::config::Algo::Ic3net).then(|| {
        let e = cfg.train.n_envs;
        (e / n_actors + usize::from(k < e % n_actors)).max(1)
    })
}

/// Send SIGINT (a clean stop) to a child.
pub(crate) fn interrupt(child: &Child) {
    // SAFETY: kill(2) on a pid we spawned and have not reaped; no memory is touched.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
}

fn spawn(exe: &Path, args: &[String], log: Option<&Path>) -> anyhow::Result<Child> {
    let log = match log {
        Some(log) => Some(
            std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?,
        ),
        None => None,
    };
    spawn_logged(exe, args, log, false)
}

/// Start `exe args` with stdout and stderr into `log` (else inherited); the child stops with
/// SIGTERM when this process dies. `own_group`: in a process group of its own, so that a
/// terminal's Ctrl-C reaches it only as this process forwards it (once).
pub(crate) fn spawn_logged(
    exe: &Path,
    args: &[String],
    log: Option<std::fs::File>,
    own_group: bool,
) -> anyhow::Result<Child> {
    let mut cmd = Command::new(exe);
    cmd.args(args).stdin(Stdio::null());
    if own_group {
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
    }
    // A child gets SIGTERM — a clean stop with a checkpoint — when the launcher dies, even
    // by SIGKILL, instead of running on as an orphan.
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl(2) is async-signal-safe, the only call between fork and exec here.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    if let Some(f) = log {
        let f2 = f.try_clone()?;
        cmd.stdout(f).stderr(f2);
    }
    cmd.spawn()
        .with_context(|| format!("starting {} {}", exe.display(), args.join(" ")))
}

/// The cluster's config, run directory and results root: fresh, from `--config`, `--set` and
/// `--seed` under `--runs`; resumed, from the run's own `config.toml` (plus `--set`) in the
/// directory `--resume` names, whose parent is then the root.
fn cluster_run(args: &TrainArgs) -> anyhow::Result<(comix::config::Config, PathBuf, PathBuf)> {
    match &args.resume {
        Some(dir) => {
            let name = dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .ok_or_else(|| {
                    anyhow::anyhow!("--resume {}: not a run directory", dir.display())
                })?;
            // The learner finds the run as <root>/<name>: the directory's name is the run's.
            let mut set = args.cfg.set.clone();
            set.push(format!("name={name}"));
            let config = crate::load_config(Some(&dir.join("config.toml")), &set)?;
            let root = match dir.parent() {
                Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
                _ => PathBuf::from("."),
            };
            Ok((config, dir.clone(), root))
        }
        None => {
            let mut set = args.cfg.set.clone();
            if let Some(seed) = args.seed {
                set.push(format!("seed={seed}"));
            }
            let config = crate::load_config(args.cfg.config.as_deref(), &set)?;
            let run_dir = args.runs.join(&config.name);
            Ok((config, run_dir, args.runs.clone()))
        }
    }
}

/// The local cluster: the learner and N actors as processes on loopback; the learner's
/// progress line is the cluster's; Ctrl-C is forwarded; actors log to `runs/<name>/actor-K.log`.
pub(crate) fn run_cluster(args: &TrainArgs, n_actors: usize) -> anyhow::Result<()> {
    anyhow::ensure!((1..=64).contains(&n_actors), "--actors must be in 1..=64");
    let (config, run_dir, runs_root) = cluster_run(args)?;
    cluster_algo(&config)?;
    let resume = args.resume.is_some();
    let listen = endpoint_or(&config.cluster.learner_endpoint, args.listen.as_ref())?;
    let connect = listen.replace("0.0.0.0", "127.0.0.1");
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let held = run_dir.join(learner::checkpoint::CHECKPOINT_FILE).exists();
    if resume {
        anyhow::ensure!(held, "{} holds no checkpoint to resume", run_dir.display());
    } else if held && !args.overwrite {
        anyhow::bail!(
            "{} already holds a run; use --resume {} to continue it, --overwrite to start over, or --set name=OTHER",
            run_dir.display(),
            run_dir.display()
        );
    }
    // A run another learner is running now is not cleared or joined; the lock is the
    // learner's own once it starts.
    drop(learner::core::RunLock::acquire(&run_dir)?);
    if !resume && args.overwrite {
        learner::core::clear_run_outputs(&run_dir);
    }
    // Every process reads the same resolved config.
    let launch = run_dir.join("launch.toml");
    std::fs::write(&launch, config.to_toml())
        .with_context(|| format!("writing {}", launch.display()))?;
    let exe = std::env::current_exe().context("locating the comix binary")?;
    let cfg_arg = launch.to_string_lossy().into_owned();
    let runs_arg = runs_root.to_string_lossy().into_owned();

    // Secrets: the ones given, else fresh ones for this launch, so that even on loopback a
    // process without them can neither join, hear nor stop the run.
    let secrets = match security::secrets_dir(&args.security, &config.cluster.secrets) {
        Some(dir) => bus::Secrets::open(&dir)?,
        None => bus::Secrets::generate(&run_dir.join("secrets"), n_actors as u32, &[])
            .context("making the run's secrets")?,
    };
    let secrets_arg = secrets.dir().to_string_lossy().into_owned();
    let stop = stop_flag()?;
    let mut learner_args = vec![
        "learner".into(),
        "--config".into(),
        cfg_arg.clone(),
        "--listen".into(),
        listen.clone(),
        "--runs".into(),
        runs_arg,
        "--secrets".into(),
        secrets_arg.clone(),
    ];
    if args.quiet {
        learner_args.push("--quiet".into());
    }
    if args.insecure {
        learner_args.push("--insecure".into());
    }
    if resume {
        learner_args.push("--resume".into());
    } else if args.overwrite {
        // The outputs are cleared above; the learner replaces the checkpoint it finds.
        learner_args.push("--overwrite".into());
    }
    let mut learner = spawn(&exe, &learner_args, None)?;
    let mut actors: Vec<Child> = Vec::new();
    for k in 0..n_actors {
        let log = run_dir.join(format!("actor-{k}.log"));
        let a = vec![
            "actor".into(),
            "--config".into(),
            cfg_arg.clone(),
            "--learner".into(),
            connect.clone(),
            "--id".into(),
            k.to_string(),
            "--secrets".into(),
            secrets_arg.clone(),
        ];
        let mut a = a;
        if let Some(e) = actor_envs(&config, k, n_actors) {
            a.extend(["--envs".into(), e.to_string()]);
        }
        actors.push(spawn(&exe, &a, Some(&log))?);
    }
    info!(actors = n_actors, %listen, run = %config.name, "local cluster started");

    // Wait for the learner; forward Ctrl-C once; report each actor that failed once.
    let mut forwarded = false;
    let mut reported = vec![false; actors.len()];
    let status = loop {
        if stop.load(Ordering::Relaxed) && !forwarded {
            forwarded = true;
            interrupt(&learner);
            for a in &actors {
                interrupt(a);
            }
        }
        if let Some(st) = learner.try_wait()? {
            break st;
        }
        for (k, a) in actors.iter_mut().enumerate() {
            if !reported[k]
                && let Ok(Some(st)) = a.try_wait()
                && !st.success()
            {
                reported[k] = true;
                warn!(actor = k, status = %st, "actor exited");
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    // The learner published Control::Stop on its way out; give actors time to finish.
    let deadline = Instant::now() + Duration::from_secs(15);
    for a in &mut actors {
        while a.try_wait()?.is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(50));
        }
        if a.try_wait()?.is_none() {
            interrupt(a);
            std::thread::sleep(Duration::from_millis(500));
            let _ = a.kill();
            let _ = a.wait();
        }
    }
    if forwarded && status.code() == Some(i32::from(crate::EXIT_INTERRUPTED)) {
        return Err(crate::Interrupted.into());
    }
    anyhow::ensure!(status.success(), "the learner exited with {status}");
    Ok(())
}

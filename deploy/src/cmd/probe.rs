//! `comix probe`: a health check for containers and scripts. Opens a Zenoh client session to
//! the learner and succeeds iff the run's `weights/latest` queryable answers with weights.

use std::time::{Duration, Instant};

use anyhow::Context;
use proto::bus::SessionSettings;
use proto::{RunId, Weights, keys};
use zenoh::Wait;

use crate::cli::ProbeArgs;

pub(crate) fn run(args: ProbeArgs) -> anyhow::Result<()> {
    let config = crate::load_config(args.cfg.config.as_deref(), &args.cfg.set)?;
    let learner = args
        .learner
        .unwrap_or_else(|| config.cluster.learner_endpoint.clone());
    proto::bus::validate_endpoint(&learner)
        .map_err(|m| anyhow::anyhow!(m))
        .context("bad endpoint")?;
    let run = RunId::new(config.name.clone())?;
    let deadline = Instant::now() + Duration::from_secs(args.timeout_s.max(1));
    let session = open(&learner, args.timeout_s.max(1))?;
    let found = loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break None;
        }
        if let Some(w) = latest(&session, &run, left.min(Duration::from_secs(1))) {
            break Some(w);
        }
        std::thread::sleep(
            Duration::from_millis(200).min(deadline.saturating_duration_since(Instant::now())),
        );
    };
    let _ = session.close().wait();
    match found {
        Some(w) => {
            println!(
                "learner of run {run} at {learner}: weights v{}, {} updates, {} env steps",
                w.version, w.updates, w.env_steps
            );
            Ok(())
        }
        None => anyhow::bail!(
            "no weights from the learner of run {run} at {learner} within {} s",
            args.timeout_s.max(1)
        ),
    }
}

/// A client session of the actors' settings, except that connecting gives up after `timeout_s`
/// (an actor waits for its learner forever; a health check must not).
fn open(learner: &str, timeout_s: u64) -> anyhow::Result<zenoh::Session> {
    let mut config = zenoh::Config::default();
    let mut pairs = SessionSettings::member(learner).json5_pairs();
    pairs.retain(|(k, _)| {
        !k.starts_with("connect/timeout_ms") && !k.starts_with("connect/exit_on_failure")
    });
    pairs.push(("connect/timeout_ms", (timeout_s * 1000).to_string()));
    pairs.push(("connect/exit_on_failure", "true".to_string()));
    for (key, value) in pairs {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("{key} = {value}: {e}"))?;
    }
    zenoh::open(config)
        .wait()
        .map_err(|e| anyhow::anyhow!("no connection to the learner at {learner}: {e}"))
}

/// One `get` on the learner's queryable; the first reply that decodes.
fn latest(session: &zenoh::Session, run: &RunId, timeout: Duration) -> Option<Weights> {
    let replies = session
        .get(keys::weights_latest(run))
        .timeout(timeout)
        .wait()
        .ok()?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result()
            && let Ok(w) = proto::decode::<Weights>(&sample.payload().to_bytes())
        {
            return Some(w);
        }
    }
    None
}

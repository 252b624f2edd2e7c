//! `comix probe`: a health check for containers and scripts. Opens a Zenoh client session to
//! the learner and succeeds iff the run's `weights/latest` queryable answers with weights.

use std::time::{Duration, Instant};

use anyhow::Context;
use bus::Session;
use proto::{RunId, Weights, keys};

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
    let dir = crate::cmd::security::secrets_dir(&args.security, &config.cluster.secrets);
    let security = crate::cmd::security::viewer(dir.as_deref(), &learner)?;
    let settings = proto::bus::SessionSettings::member(&learner).with_security(security);
    let session = open(&settings, &learner, args.timeout_s.max(1))?;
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
    session.close();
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
fn open(
    settings: &proto::bus::SessionSettings,
    learner: &str,
    timeout_s: u64,
) -> anyhow::Result<Session> {
    Session::open_bounded(settings, Duration::from_secs(timeout_s))
        .map_err(|e| anyhow::anyhow!("no connection to the learner at {learner}: {e}"))
}

/// One query of the learner's queryable; the first reply that decodes.
fn latest(session: &Session, run: &RunId, timeout: Duration) -> Option<Weights> {
    session.fetch_latest(keys::weights_latest(run), timeout)
}

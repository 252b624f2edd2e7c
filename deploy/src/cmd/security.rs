//! `comix secrets`, and what every bus command does with `--secrets` (ARCHITECTURE.md
//! "Security"): the learner checks clients with the directory's dictionary and ACL, actors and
//! tools present their own credentials, and `quic/` endpoints add mutual TLS (QUIC is TLS 1.3 over UDP).

use std::path::{Path, PathBuf};

use anyhow::Context;
use bus::Secrets;
use proto::RunId;
use proto::bus::{is_encrypted, refuse_listen};
use proto::security::{Security, VIEWER_USER, actor_user};
use tracing::warn;

use crate::cli::{SecretsArgs, SecurityArgs};

pub(crate) fn run(args: SecretsArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        (1..=4096).contains(&args.actors),
        "--actors {}: must be in 1..=4096",
        args.actors
    );
    if args.if_missing && args.out.join("ca.pem").is_file() {
        println!("secrets kept: {} holds them already", args.out.display());
        return Ok(());
    }
    let s = Secrets::generate(&args.out, args.actors, &args.host)?;
    println!(
        "secrets for a learner and actors 0..{} in {} (keys and passwords readable by you only):",
        args.actors,
        s.dir().display()
    );
    println!("  learner:  comix learner --secrets DIR --listen quic/0.0.0.0:PORT");
    println!(
        "  actor K:  comix actor --secrets DIR --id K --learner quic/HOST:PORT  (needs ca.pem and actor-K.*)"
    );
    println!("  tools:    comix probe --secrets DIR …  (viewer.*)");
    Ok(())
}

/// The secrets directory of `args`, else the config's `cluster.secrets`; `None` for neither.
pub(crate) fn secrets_dir(args: &SecurityArgs, config_dir: &str) -> Option<PathBuf> {
    args.secrets
        .clone()
        .or_else(|| (!config_dir.is_empty()).then(|| PathBuf::from(config_dir)))
}

fn open(dir: Option<&Path>, endpoint: &str) -> anyhow::Result<Option<Secrets>> {
    match dir {
        Some(d) => Ok(Some(Secrets::open(d)?)),
        None => {
            anyhow::ensure!(
                !is_encrypted(endpoint),
                "{endpoint}: a TLS endpoint needs --secrets DIR (make one with `comix secrets`)"
            );
            Ok(None)
        }
    }
}

/// The learner's security on `listen`, refusing an unprotected listener off loopback unless
/// `insecure`.
pub(crate) fn learner(
    dir: Option<&Path>,
    run: &RunId,
    listen: &str,
    insecure: bool,
) -> anyhow::Result<Security> {
    let security = match open(dir, listen)? {
        Some(s) => s
            .learner(run, is_encrypted(listen))
            .context("reading the secrets")?,
        None => Security::open(),
    };
    if let Some(why) = refuse_listen(listen, &security) {
        anyhow::ensure!(insecure, "{why}");
        warn!(%listen, "--insecure: {why}");
    }
    Ok(security)
}

/// Actor `id`'s credentials for the learner at `learner`.
pub(crate) fn actor(dir: Option<&Path>, id: u32, learner: &str) -> anyhow::Result<Security> {
    client(dir, &actor_user(id), learner)
}

/// The read-only tools' credentials.
pub(crate) fn viewer(dir: Option<&Path>, learner: &str) -> anyhow::Result<Security> {
    client(dir, VIEWER_USER, learner)
}

fn client(dir: Option<&Path>, user: &str, learner: &str) -> anyhow::Result<Security> {
    Ok(match open(dir, learner)? {
        Some(s) => s
            .client(user, is_encrypted(learner))
            .with_context(|| format!("reading {user}'s credentials"))?,
        None => Security::open(),
    })
}

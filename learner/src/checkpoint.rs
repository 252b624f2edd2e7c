//! Checkpoints: everything a resume needs, written atomically (temp file, fsync, rename).
//!
//! `runs/<name>/checkpoint.bin` holds a magic, a JSON header with the trainer's counters and
//! RNG ([`TrainerState`]), the learner's state (online and target networks, mixers, both
//! optimisers, its update counter) and the policy weights, followed by a checksum of all of it,
//! so a truncated or corrupted file is refused with a clear error rather than half-loaded.
//! `runs/<name>/policy.bin` repeats the policy weights alone for `comix eval`.
//!
//! Not saved: the replay buffer (20 000 steps of sequences); a resumed run refills it and
//! updates start again once it holds `warmup_steps`. Episodes in flight restart.

use std::io::Write;
use std::path::{Path, PathBuf};

use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use crate::Error;

const MAGIC: &[u8; 8] = b"COMIXCK2";
/// File name of the full checkpoint in the run directory (`runs/<name>/checkpoint.bin`).
pub const CHECKPOINT_FILE: &str = "checkpoint.bin";
/// File name of the policy weights alone (`runs/<name>/policy.bin`, also `best/policy.bin`),
/// loaded by `comix eval`.
pub const POLICY_FILE: &str = "policy.bin";

/// The trainer's own counters and schedule position (ε is a function of `env_steps`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// Env steps taken, across resumes (the `env_steps` of every `metrics.jsonl` record).
    pub env_steps: u64,
    /// Gradient updates made, skipped non-finite ones included (the records' `updates`).
    pub updates: u64,
    /// Training episodes recorded (the records' `episodes`).
    pub episodes: u64,
    /// Fractional updates owed to the replay ratio.
    pub update_credit: f64,
    /// Env steps at which updates began (end of warm-up), for the replay-ratio metric.
    pub learning_since: Option<u64>,
    /// Replay sampling RNG.
    pub rng: Xoshiro256PlusPlus,
    /// How many times this run was resumed (env seeds of a resume derive from it).
    pub resumes: u64,
    /// Seconds of training up to this checkpoint, across resumes (the records' `wall_s`).
    pub wall_s: f64,
}

/// A whole checkpoint in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The trainer's counters and RNG (the JSON header).
    pub trainer: TrainerState,
    /// `Learner::state_bytes`: online and target networks, mixers, both optimisers and the
    /// learner's update counter.
    pub learner: Vec<u8>,
    /// `Learner::policy_bytes`: the delivered weights (the EMA copy when `train.optim.ema_tau >
    /// 0`), also written alone as `policy.bin`.
    pub policy: Vec<u8>,
}

/// Write `bytes` to `path` atomically: a sibling temp file, fsync, rename over the target.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    let tmp = path.with_extension("tmp");
    let written = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io("creating", &tmp, e))?;
        f.write_all(bytes)
            .map_err(|e| Error::io("writing", &tmp, e))?;
        f.sync_all().map_err(|e| Error::io("syncing", &tmp, e))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(|e| Error::io("renaming into", path, e))
    })();
    // A failed write (a full disk) leaves the previous file as it was and no temp file.
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

impl Checkpoint {
    /// Serialise: magic | u32 header len | header JSON | u64 len | learner | u64 len | policy | u64 checksum.
    pub fn to_bytes(&self) -> Vec<u8> {
        // A struct of numbers and an RNG state serialises infallibly.
        let header = serde_json::to_vec(&self.trainer).unwrap_or_default();
        let mut out =
            Vec::with_capacity(64 + header.len() + self.learner.len() + self.policy.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&(self.learner.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.learner);
        out.extend_from_slice(&(self.policy.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.policy);
        let sum = proto::checksum64(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Parse and verify; `origin` names the file in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self, Error> {
        let bad = |reason: &str| Error::Checkpoint {
            path: origin.to_path_buf(),
            reason: reason.into(),
        };
        if bytes.len() < MAGIC.len() + 4 + 8 + 8 + 8 || &bytes[..8] != MAGIC {
            return Err(bad("not a comix checkpoint (bad magic or too short)"));
        }
        let (body, sum) = bytes.split_at(bytes.len() - 8);
        let sum = u64::from_le_bytes(sum.try_into().map_err(|_| bad("truncated"))?);
        if proto::checksum64(body) != sum {
            return Err(bad("checksum mismatch: the file is truncated or corrupted"));
        }
        let mut pos: usize = 8;
        let mut take = |len: usize| -> Result<&[u8], Error> {
            let end = pos
                .checked_add(len)
                .filter(|&e| e <= body.len())
                .ok_or_else(|| bad("truncated section"))?;
            let s = &body[pos..end];
            pos = end;
            Ok(s)
        };
        let hlen = u32::from_le_bytes(take(4)?.try_into().map_err(|_| bad("truncated"))?) as usize;
        let trainer: TrainerState =
            serde_json::from_slice(take(hlen)?).map_err(|e| bad(&format!("bad header: {e}")))?;
        let llen = u64::from_le_bytes(take(8)?.try_into().map_err(|_| bad("truncated"))?) as usize;
        let learner = take(llen)?.to_vec();
        let plen = u64::from_le_bytes(take(8)?.try_into().map_err(|_| bad("truncated"))?) as usize;
        let policy = take(plen)?.to_vec();
        Ok(Self {
            trainer,
            learner,
            policy,
        })
    }

    /// Save into `dir` (checkpoint.bin and policy.bin, each atomically).
    pub fn save(&self, dir: &Path) -> Result<(), Error> {
        write_atomic(&dir.join(CHECKPOINT_FILE), &self.to_bytes())?;
        write_atomic(&dir.join(POLICY_FILE), &self.policy)
    }

    /// Load `dir/checkpoint.bin`.
    pub fn load(dir: &Path) -> Result<Self, Error> {
        let path = dir.join(CHECKPOINT_FILE);
        let bytes = std::fs::read(&path).map_err(|e| Error::io("reading checkpoint", &path, e))?;
        Self::from_bytes(&bytes, &path)
    }
}

/// File name of the policy in the safetensors format, beside `policy.bin` (and in `best/`).
pub const SAFETENSORS_FILE: &str = "policy.safetensors";

/// Write `dir/policy.safetensors` for `net` (atomically), with the run's config, `which`
/// (`latest` or `best`) and the step counters of `st` in its metadata.
pub fn write_policy_safetensors(
    dir: &Path,
    cfg: &comix::config::Config,
    net: &comix::model::CoMixNet,
    which: &str,
    st: &TrainerState,
) -> Result<(), Error> {
    let mut meta = std::collections::HashMap::new();
    meta.insert(comix::model::export::CONFIG_KEY.to_string(), cfg.to_toml());
    meta.insert("policy".to_string(), which.to_string());
    meta.insert("env_steps".to_string(), st.env_steps.to_string());
    meta.insert("updates".to_string(), st.updates.to_string());
    let bytes = comix::model::export::to_safetensors(net, meta)?;
    write_atomic(&dir.join(SAFETENSORS_FILE), &bytes)
}

/// The policy weights of a run directory (for evaluation).
pub fn load_policy(dir: &Path) -> Result<Vec<u8>, Error> {
    let path: PathBuf = dir.join(POLICY_FILE);
    std::fs::read(&path).map_err(|e| Error::io("reading policy weights", &path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn sample() -> Checkpoint {
        Checkpoint {
            trainer: TrainerState {
                env_steps: 1234,
                updates: 56,
                episodes: 7,
                update_credit: 0.5,
                learning_since: Some(1000),
                rng: Xoshiro256PlusPlus::seed_from_u64(3),
                resumes: 1,
                wall_s: 9.5,
            },
            learner: (0..1000).map(|i| (i % 251) as u8).collect(),
            policy: vec![1, 2, 3],
        }
    }

    #[test]
    fn round_trips_through_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let ck = sample();
        ck.save(dir.path()).unwrap();
        assert_eq!(Checkpoint::load(dir.path()).unwrap(), ck);
        assert_eq!(load_policy(dir.path()).unwrap(), vec![1, 2, 3]);
        assert!(
            !dir.path().join("checkpoint.tmp").exists(),
            "temp file renamed away"
        );
    }

    #[test]
    fn corruption_and_truncation_are_refused() {
        let bytes = sample().to_bytes();
        let p = Path::new("x/checkpoint.bin");
        for cut in [0, 7, 20, bytes.len() / 2, bytes.len() - 1] {
            let err = Checkpoint::from_bytes(&bytes[..cut], p)
                .unwrap_err()
                .to_string();
            assert!(err.contains("x/checkpoint.bin"), "{err}");
        }
        let mut flipped = bytes.clone();
        flipped[100] ^= 0x40;
        let err = Checkpoint::from_bytes(&flipped, p).unwrap_err().to_string();
        assert!(err.contains("checksum"), "{err}");
    }
}

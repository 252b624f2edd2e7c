//! `metrics.jsonl`: one JSON object per line, `{"kind", "env_steps", "updates", "wall_s", <name>: value…}`,
//! with metric names in cleanrl style (`charts/team_return`, `losses/td`, `coord/rate`,
//! `perf/env_steps_per_s`). `comix plot` reads these files back. Each record also goes to the
//! run's TensorBoard event file ([`crate::tfevents`]) as scalars of the same names, stepped by
//! env steps.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

use crate::Error;
use crate::tfevents::EventWriter;

/// Appends metric records to a run's `metrics.jsonl`.
pub struct MetricsWriter {
    path: PathBuf,
    out: BufWriter<File>,
    events: EventWriter,
}

/// Where a record sits on the run's axes.
#[derive(Clone, Copy, Debug)]
pub struct Stamp {
    /// Env steps taken (`env_steps`).
    pub env_steps: u64,
    /// Gradient updates made (`updates`).
    pub updates: u64,
    /// Training episodes recorded (`episodes`).
    pub episodes: u64,
    /// Seconds of training across resumes (`wall_s`, written rounded to milliseconds).
    pub wall_s: f64,
}

impl MetricsWriter {
    /// Open for appending (a resumed run continues the same file) and start a new TensorBoard
    /// event file in the same directory.
    pub fn open(path: &Path) -> Result<Self, Error> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| Error::io("opening metrics", path, e))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        Ok(Self {
            path: path.to_path_buf(),
            out: BufWriter::new(file),
            events: EventWriter::create(dir)?,
        })
    }

    /// Put the run's resolved config (TOML) into the event file as text (tag `config`).
    pub fn config_text(&mut self, toml: &str) -> Result<(), Error> {
        // Indented four spaces: a code block in TensorBoard's markdown.
        let block: String = toml.lines().map(|l| format!("    {l}\n")).collect();
        self.events.text(unix_now(), 0, "config", &block)
    }

    /// Write one record of `kind` ("episode", "train", "eval", "system").
    pub fn write(&mut self, kind: &str, at: Stamp, values: &[(&str, f64)]) -> Result<(), Error> {
        let mut m = Map::new();
        m.insert("kind".into(), Value::from(kind));
        m.insert("env_steps".into(), Value::from(at.env_steps));
        m.insert("updates".into(), Value::from(at.updates));
        m.insert("episodes".into(), Value::from(at.episodes));
        m.insert(
            "wall_s".into(),
            Value::from((at.wall_s * 1000.0).round() / 1000.0),
        );
        for (k, v) in values {
            if v.is_finite() {
                m.insert((*k).into(), Value::from(*v));
            }
        }
        let line = Value::Object(m).to_string();
        writeln!(self.out, "{line}").map_err(|e| Error::io("writing metrics", &self.path, e))?;
        self.events.scalars(unix_now(), at.env_steps, values)
    }

    /// Write the buffered records through to the file.
    pub fn flush(&mut self) -> Result<(), Error> {
        self.out
            .flush()
            .map_err(|e| Error::io("writing metrics", &self.path, e))?;
        self.events.flush()
    }
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs_f64()
}

/// Read every record of a metrics file (lines that fail to parse are skipped and counted).
pub fn read_records(path: &Path) -> Result<(Vec<Map<String, Value>>, usize), Error> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("reading metrics", path, e))?;
    let mut bad = 0;
    let mut out = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        match serde_json::from_str::<Value>(line) {
            Ok(Value::Object(m)) => out.push(m),
            _ => bad += 1,
        }
    }
    Ok((out, bad))
}

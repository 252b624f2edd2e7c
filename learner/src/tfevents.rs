//! TensorBoard event files beside `metrics.jsonl` (docs/design.md "Diagnostics"): every
//! metrics record becomes one `Event` whose `Summary` holds the record's values as scalars under
//! the same names, stepped by env steps, so `tensorboard --logdir runs` shows a run's curves.
//! The run's resolved config is written once as a text summary (tag `config`).
//!
//! The format is TensorFlow's: a TFRecord stream (`u64` length, masked CRC-32C of it, the bytes,
//! masked CRC-32C of them) of `tensorflow.Event` protocol buffers
//! (`tensorflow/core/util/event.proto`, `core/framework/summary.proto`, `tensor.proto`). Only the
//! handful of fields written here are encoded, by hand: a protobuf library would bring a code
//! generator for six fields.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::Error;

/// The `file_version` of TensorBoard's current event format, the first event of every file.
const FILE_VERSION: &str = "brain.Event:2";
/// `tensorflow.DataType.DT_STRING`.
const DT_STRING: u64 = 7;

/// Appends events to one `events.out.tfevents.<time>.<host>.<pid>` file of a run directory (a
/// resumed run starts a new file in the same directory; TensorBoard reads them as one run).
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Create a new event file in `dir` and write the file-version event.
    pub fn create(dir: &Path) -> Result<Self, Error> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let host = hostname();
        let path = dir.join(format!(
            "events.out.tfevents.{}.{host}.{}",
            now.as_secs(),
            std::process::id()
        ));
        let file = File::create(&path).map_err(|e| Error::io("creating", &path, e))?;
        let mut w = Self {
            path,
            out: BufWriter::new(file),
        };
        let mut ev = Proto::default();
        ev.double(1, now.as_secs_f64());
        ev.bytes(3, FILE_VERSION.as_bytes());
        w.record(&ev.0)?;
        Ok(w)
    }

    /// The event file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One event at `step` with every finite `(tag, value)` as a scalar.
    pub fn scalars(
        &mut self,
        wall_time: f64,
        step: u64,
        values: &[(&str, f64)],
    ) -> Result<(), Error> {
        let mut summary = Proto::default();
        for (tag, v) in values.iter().filter(|(_, v)| v.is_finite()) {
            let mut value = Proto::default();
            value.bytes(1, tag.as_bytes());
            // `float simple_value = 2`: TensorBoard's scalars are f32.
            value.float(2, *v as f32);
            summary.bytes(1, &value.0);
        }
        self.event(wall_time, step, &summary.0)
    }

    /// One event at `step` holding `text` under `tag` for TensorBoard's text plugin (a scalar
    /// string tensor whose metadata names the plugin `text`).
    pub fn text(&mut self, wall_time: f64, step: u64, tag: &str, text: &str) -> Result<(), Error> {
        let mut plugin = Proto::default();
        plugin.bytes(1, b"text");
        let mut metadata = Proto::default();
        metadata.bytes(1, &plugin.0);
        let mut tensor = Proto::default();
        tensor.varint(1, DT_STRING);
        tensor.bytes(2, &[]); // a scalar: a shape with no dims
        tensor.bytes(8, text.as_bytes());
        let mut value = Proto::default();
        value.bytes(1, tag.as_bytes());
        value.bytes(9, &metadata.0);
        value.bytes(8, &tensor.0);
        let mut summary = Proto::default();
        summary.bytes(1, &value.0);
        self.event(wall_time, step, &summary.0)
    }

    /// Write the buffered events through to the file.
    pub fn flush(&mut self) -> Result<(), Error> {
        self.out
            .flush()
            .map_err(|e| Error::io("writing events", &self.path, e))
    }

    /// `Event { wall_time = 1, step = 2, summary = 5 }`.
    fn event(&mut self, wall_time: f64, step: u64, summary: &[u8]) -> Result<(), Error> {
        let mut ev = Proto::default();
        ev.double(1, wall_time);
        ev.varint(2, step);
        ev.bytes(5, summary);
        self.record(&ev.0)
    }

    /// One TFRecord: length, its masked CRC, the data, its masked CRC.
    fn record(&mut self, data: &[u8]) -> Result<(), Error> {
        let len = (data.len() as u64).to_le_bytes();
        let mut frame = Vec::with_capacity(data.len() + 16);
        frame.extend_from_slice(&len);
        frame.extend_from_slice(&masked_crc(&len).to_le_bytes());
        frame.extend_from_slice(data);
        frame.extend_from_slice(&masked_crc(data).to_le_bytes());
        self.out
            .write_all(&frame)
            .map_err(|e| Error::io("writing events", &self.path, e))
    }
}

/// Remove the event files of `dir` (a run started over with `--overwrite`).
pub fn remove_event_files(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        if e.file_name()
            .to_string_lossy()
            .starts_with("events.out.tfevents.")
        {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// TFRecord's masked CRC-32C: `((crc >> 15) | (crc << 17)) + 0xa282ead8`.
pub fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty() && h.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'))
        .unwrap_or_else(|| "localhost".to_string())
}

/// A protobuf message being encoded (wire types: 0 varint, 1 fixed64, 2 length-delimited,
/// 5 fixed32).
#[derive(Default)]
struct Proto(Vec<u8>);

impl Proto {
    fn key(&mut self, field: u32, wire: u8) {
        self.raw_varint(u64::from(field) << 3 | u64::from(wire));
    }

    fn raw_varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.0.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.0.push(v as u8);
    }

    fn varint(&mut self, field: u32, v: u64) {
        self.key(field, 0);
        self.raw_varint(v);
    }

    fn double(&mut self, field: u32, v: f64) {
        self.key(field, 1);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    fn float(&mut self, field: u32, v: f32) {
        self.key(field, 5);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    fn bytes(&mut self, field: u32, b: &[u8]) {
        self.key(field, 2);
        self.raw_varint(b.len() as u64);
        self.0.extend_from_slice(b);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_crc_matches_tensorflows_known_value() {
        // crc32c("123456789") = 0xe3069283 (the CRC-32C check value); masked by hand:
        // ((0xe3069283 >> 15) | (0xe3069283 << 17)) + 0xa282ead8 = 0xc78ab0e5 (mod 2^32).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xc78a_b0e5);
    }

    #[test]
    fn varints_encode_as_protobuf_does() {
        let mut p = Proto::default();
        p.varint(2, 300);
        // key (2 << 3 | 0) = 0x10, 300 = 0xac 0x02
        assert_eq!(p.0, vec![0x10, 0xac, 0x02]);
    }
}

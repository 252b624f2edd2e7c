//! The TensorBoard event files a run writes, read back with an independent reader: the TFRecord
//! framing checked here, the `tensorflow.Event` protos decoded by prost from TensorFlow's field
//! numbers (`tensorflow/core/util/event.proto`, `core/framework/summary.proto`), compared with
//! `metrics.jsonl` record by record.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use comix::config::Config;
use learner::local::{LocalOptions, train};
use prost::Message;

#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<Value>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct Value {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
    #[prost(message, optional, tag = "8")]
    tensor: Option<TensorProto>,
    #[prost(message, optional, tag = "9")]
    metadata: Option<SummaryMetadata>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct SummaryMetadata {
    #[prost(message, optional, tag = "1")]
    plugin_data: Option<PluginData>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct PluginData {
    #[prost(string, tag = "1")]
    plugin_name: String,
}

#[derive(Clone, PartialEq, prost::Message)]
struct TensorProto {
    #[prost(int32, tag = "1")]
    dtype: i32,
    #[prost(bytes = "vec", repeated, tag = "8")]
    string_val: Vec<Vec<u8>>,
}

/// CRC-32C masked as TFRecord does (`tensorflow/core/lib/hash/crc32c.h`), bitwise, so the test
/// shares no checksum code with the writer.
fn masked_crc(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0x82f6_3b78
            } else {
                crc >> 1
            };
        }
    }
    let crc = !crc;
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn read_events(path: &Path) -> Vec<Event> {
    let bytes = std::fs::read(path).unwrap();
    let (mut pos, mut out) = (0, Vec::new());
    while pos < bytes.len() {
        let len_bytes = &bytes[pos..pos + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let crc = u32::from_le_bytes(bytes[pos + 8..pos + 12].try_into().unwrap());
        assert_eq!(crc, masked_crc(len_bytes), "length crc at {pos}");
        let data = &bytes[pos + 12..pos + 12 + len];
        let crc = u32::from_le_bytes(bytes[pos + 12 + len..pos + 16 + len].try_into().unwrap());
        assert_eq!(crc, masked_crc(data), "data crc at {pos}");
        out.push(Event::decode(data).unwrap());
        pos += 16 + len;
    }
    out
}

fn tiny() -> Config {
    let text = r#"
name = "tb"
seed = 4
[env]
kind = "switch"
n_agents = 2
horizon = 20
[agent]
hidden = 16
coord_hidden = 16
mixer_hidden = 8
[train]
env_steps = 600
n_envs = 2
log_every = 5
checkpoint_every = 10
[train.replay]
batch_size = 4
chunk_len = 2
capacity = 1000
warmup_steps = 100
ratio = 0.05
[eval]
every_episodes = 10
episodes = 2
"#;
    Config::from_toml_str(text, Path::new("tb.toml"), &[]).unwrap()
}

#[test]
fn event_files_hold_the_same_scalars_as_metrics_jsonl() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("tb");
    let opts = LocalOptions {
        run_dir: run_dir.clone(),
        resume: false,
        progress: false,
    };
    train(&tiny(), &opts, &AtomicBool::new(false)).unwrap();
    let files: Vec<_> = std::fs::read_dir(&run_dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains("tfevents"))
        .collect();
    assert_eq!(files.len(), 1, "one event file per process");
    let events = read_events(&files[0].path());
    assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));

    // The config as text for TensorBoard's text plugin.
    let text = &events[1].summary.as_ref().unwrap().value[0];
    assert_eq!(text.tag, "config");
    let plugin = text.metadata.as_ref().and_then(|m| m.plugin_data.as_ref());
    assert_eq!(plugin.map(|p| p.plugin_name.as_str()), Some("text"));
    let tensor = text.tensor.as_ref().unwrap();
    assert_eq!(tensor.dtype, 7, "DT_STRING");
    let toml = String::from_utf8(tensor.string_val[0].clone()).unwrap();
    assert!(toml.contains("name = \"tb\""), "{toml}");

    // Every metrics record is one event at its env steps with the same values.
    let (records, bad) = learner::metrics::read_records(&run_dir.join("metrics.jsonl")).unwrap();
    assert_eq!(bad, 0);
    let scalars = &events[2..];
    assert_eq!(scalars.len(), records.len());
    let mut kinds = std::collections::BTreeSet::new();
    for (rec, ev) in records.iter().zip(scalars) {
        kinds.insert(rec["kind"].as_str().unwrap().to_string());
        assert_eq!(ev.step as u64, rec["env_steps"].as_u64().unwrap());
        let values = &ev.summary.as_ref().unwrap().value;
        let skip = ["kind", "env_steps", "updates", "episodes", "wall_s"];
        let expected: Vec<(&String, f64)> = rec
            .iter()
            .filter(|(k, _)| !skip.contains(&k.as_str()))
            .map(|(k, v)| (k, v.as_f64().unwrap()))
            .collect();
        assert_eq!(values.len(), expected.len(), "{rec:?}");
        for (name, v) in expected {
            let got = values
                .iter()
                .find(|x| &x.tag == name)
                .unwrap_or_else(|| panic!("{name}"));
            let got = got.simple_value.unwrap();
            assert!(
                (f64::from(got) - v).abs() <= 1e-6 * v.abs().max(1.0),
                "{name}: {got} vs {v}"
            );
        }
    }
    for kind in ["episode", "train", "eval"] {
        assert!(kinds.contains(kind), "{kinds:?}");
    }
}

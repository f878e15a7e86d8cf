//! TensorBoard event files from the learner's metrics, so that `tensorboard --logdir runs/`
//! shows every run's curves. The format: TFRecord framing (length, masked CRC-32C of the
//! length, the record, masked CRC-32C of the record) around `tensorflow.Event` protobufs,
//! the first carrying the file version, each later one a step's scalars as
//! `Summary.Value { tag, simple_value }`.

use prost::Message;
use serde_json::Value;

/// Event files are found by this prefix (`events.out.tfevents.<time>.<host>`).
pub const EVENTS_PREFIX: &str = "events.out.tfevents";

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
    value: Vec<SummaryValue>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

/// TFRecord's masked CRC-32C: the CRC rotated right by 15 bits plus a constant.
pub fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn record(data: &[u8], out: &mut Vec<u8>) {
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
}

/// The tag a metric goes under: evaluations as `eval/…`, everything else as `train/…`.
fn tag_of(key: &str) -> String {
    match key.strip_prefix("eval_") {
        Some(rest) => format!("eval/{rest}"),
        None => format!("train/{key}"),
    }
}

/// The record an event file opens with: the file version.
pub fn version_record(wall_time: f64) -> Vec<u8> {
    let version = Event {
        wall_time,
        step: 0,
        file_version: Some("brain.Event:2".into()),
        summary: None,
    };
    let mut out = Vec::new();
    record(&version.encode_to_vec(), &mut out);
    out
}

/// One metrics line's record: an event at its `step`, one scalar per numeric field.
pub fn line_record(line: &Value, wall_time: f64) -> anyhow::Result<Vec<u8>> {
    let row = line
        .as_object()
        .ok_or_else(|| anyhow::anyhow!("a metrics line is not a JSON object: {line}"))?;
    let step = row.get("step").and_then(Value::as_i64).unwrap_or(0);
    let value = row
        .iter()
        .filter(|(k, _)| k.as_str() != "step")
        .filter_map(|(k, v)| {
            Some(SummaryValue {
                tag: tag_of(k),
                simple_value: Some(v.as_f64()? as f32),
            })
        })
        .collect();
    let event = Event {
        wall_time,
        step,
        file_version: None,
        summary: Some(Summary { value }),
    };
    let mut out = Vec::new();
    record(&event.encode_to_vec(), &mut out);
    Ok(out)
}

/// An event file of the learner's JSON-lines metrics: the version record, then one event
/// per line; `wall_time` (seconds since the epoch) stamps them all.
pub fn events_from_jsonl(text: &str, wall_time: f64) -> anyhow::Result<Vec<u8>> {
    let mut out = version_record(wall_time);
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let row: Value = serde_json::from_str(line)
            .map_err(|e| anyhow::anyhow!("a metrics line is not a JSON object: {e}"))?;
        out.extend(line_record(&row, wall_time)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_are_framed_with_masked_crcs() {
        // CRC-32C("123456789") = 0xE3069283 (the check value of the Castagnoli CRC).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
        let bytes =
            events_from_jsonl("{\"step\":10,\"loss\":1.5,\"eval_score\":3.0}\n", 1.0).unwrap();
        let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(
            u32::from_le_bytes(bytes[8..12].try_into().unwrap()),
            masked_crc(&bytes[..8])
        );
        let first = Event::decode(&bytes[12..12 + len]).unwrap();
        assert_eq!(first.file_version.as_deref(), Some("brain.Event:2"));
        let second_at = 12 + len + 4;
        let len2 = u64::from_le_bytes(bytes[second_at..second_at + 8].try_into().unwrap()) as usize;
        let e = Event::decode(&bytes[second_at + 12..second_at + 12 + len2]).unwrap();
        assert_eq!(e.step, 10);
        let tags: Vec<&str> = e
            .summary
            .as_ref()
            .unwrap()
            .value
            .iter()
            .map(|v| v.tag.as_str())
            .collect();
        assert_eq!(tags, ["eval/score", "train/loss"]);
        assert_eq!(bytes.len(), second_at + 12 + len2 + 4);
    }
}

//! TensorBoard event files from a run's own logs (issue 20: logs that dashboards read). A run directory's
//! `metrics.jsonl` (one JSON object per update or round) and `eval.csv` (`step,mean,...`) become
//! `tb/events.out.tfevents.bsp`: every numeric field a scalar under its JSON name (nested objects joined with `/`,
//! `task_mix/walker-run`), plotted against the line's `step` (environment steps; else `round`, else `update`, else
//! the line's index), and the evaluations as `eval/mean_return`. The file is written whole and atomically from the
//! logs each time, so it always matches them, a resumed run included (the logs are truncated to the checkpoint on
//! resume), and it carries no clock of its own: its wall times are the steps, so the same logs give the same bytes.
//!
//! The format is TensorFlow's record file: per record `u64 length`, `u32 masked crc32c(length)`, the bytes of an
//! `Event` protocol buffer, `u32 masked crc32c(bytes)`; the first event holds `file_version = "brain.Event:2"`, the
//! others `{wall_time, step, summary {value {tag, simple_value}}}`. Encoded here by hand (a dozen lines of
//! protobuf) rather than through a crate: the maintained TensorBoard writers for Rust pull in a protobuf toolchain.
use std::path::{Path, PathBuf};

/// Where [`export_run`] writes, relative to the run directory (`tensorboard --logdir runs/` finds it).
pub const EVENTS_FILE: &str = "tb/events.out.tfevents.bsp";

/// CRC-32C (Castagnoli), as TFRecord frames use it.
pub fn crc32c(bytes: &[u8]) -> u32 {
    const POLY: u32 = 0x82F6_3B78;
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ POLY
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn masked(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field (wire type 2).
fn bytes_field(field: u32, data: &[u8], out: &mut Vec<u8>) {
    varint(((field as u64) << 3) | 2, out);
    varint(data.len() as u64, out);
    out.extend_from_slice(data);
}

/// One `Event`: `wall_time` (1, double), `step` (2, int64), and either `file_version` (3) or a `summary` (5) of one
/// `Value { tag (1), simple_value (2, float) }`.
fn event(wall_time: f64, step: i64, body: EventBody) -> Vec<u8> {
    let mut e = Vec::new();
    varint((1 << 3) | 1, &mut e);
    e.extend_from_slice(&wall_time.to_le_bytes());
    varint(2 << 3, &mut e);
    varint(step as u64, &mut e);
    match body {
        EventBody::Version => bytes_field(3, b"brain.Event:2", &mut e),
        EventBody::Scalar(tag, v) => {
            let mut value = Vec::new();
            bytes_field(1, tag.as_bytes(), &mut value);
            varint((2 << 3) | 5, &mut value);
            value.extend_from_slice(&v.to_le_bytes());
            let mut summary = Vec::new();
            bytes_field(1, &value, &mut summary);
            bytes_field(5, &summary, &mut e);
        }
    }
    e
}

enum EventBody<'a> {
    Version,
    Scalar(&'a str, f32),
}

fn record(data: &[u8], out: &mut Vec<u8>) {
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked(crc32c(&len)).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked(crc32c(data)).to_le_bytes());
}

/// The event file of `scalars` (`(tag, step, value)`, in order).
pub fn encode(scalars: &[(String, i64, f64)]) -> Vec<u8> {
    let mut out = Vec::new();
    record(&event(0.0, 0, EventBody::Version), &mut out);
    for (tag, step, v) in scalars {
        record(
            &event(*step as f64, *step, EventBody::Scalar(tag, *v as f32)),
            &mut out,
        );
    }
    out
}

/// The numeric fields of one JSON object, nested objects joined with `/`, in key order.
fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, f64)>) {
    match v {
        serde_json::Value::Number(n) => {
            if let Some(x) = n.as_f64() {
                out.push((prefix.to_string(), x));
            }
        }
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}/{k}")
                };
                flatten(&key, x, out);
            }
        }
        _ => {}
    }
}

/// The scalars of a run directory's `metrics.jsonl` and `eval.csv` (either may be missing; a line that does not
/// parse, such as a last line cut by a kill, is skipped).
pub fn scalars_of(dir: &Path) -> Vec<(String, i64, f64)> {
    let mut out = Vec::new();
    if let Ok(text) = std::fs::read_to_string(dir.join("metrics.jsonl")) {
        for (i, line) in text.lines().enumerate() {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
                continue;
            };
            let step = ["step", "round", "update"]
                .iter()
                .find_map(|k| v.get(k).and_then(|s| s.as_i64()))
                .unwrap_or(i as i64);
            let mut fields = Vec::new();
            flatten("", &v, &mut fields);
            out.extend(
                fields
                    .into_iter()
                    .filter(|(k, _)| k != "step")
                    .map(|(k, x)| (k, step, x)),
            );
        }
    }
    if let Ok(text) = std::fs::read_to_string(dir.join("eval.csv")) {
        for line in text.lines().skip(1) {
            let mut f = line.split(',');
            if let (Some(Ok(s)), Some(Ok(m))) = (
                f.next().map(|x| x.trim().parse::<i64>()),
                f.next().map(|x| x.trim().parse::<f64>()),
            ) {
                out.push(("eval/mean_return".into(), s, m));
            }
        }
    }
    out
}

/// Writes (replaces) `dir/tb/events.out.tfevents.bsp` from the run's logs; returns its path.
pub fn export_run(dir: &Path) -> std::io::Result<PathBuf> {
    let path = dir.join(EVENTS_FILE);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    crate::fs::write_atomic(&path, &encode(&scalars_of(dir)))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // The CRC-32C check value of "123456789" (RFC 3720, B.4).
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    /// Reads the records back, checking both CRCs, and decodes the scalars (tag, step, value).
    fn decode(bytes: &[u8]) -> (bool, Vec<(String, i64, f32)>) {
        let mut i = 0;
        let mut version = false;
        let mut out = Vec::new();
        while i < bytes.len() {
            let len_b = &bytes[i..i + 8];
            let len = u64::from_le_bytes(len_b.try_into().unwrap()) as usize;
            let c = u32::from_le_bytes(bytes[i + 8..i + 12].try_into().unwrap());
            assert_eq!(c, masked(crc32c(len_b)), "length crc");
            let data = &bytes[i + 12..i + 12 + len];
            let c = u32::from_le_bytes(bytes[i + 12 + len..i + 16 + len].try_into().unwrap());
            assert_eq!(c, masked(crc32c(data)), "data crc");
            i += 16 + len;
            // Minimal protobuf walk of the fields this writer emits.
            let (mut j, mut step, mut tag, mut val) = (0, 0i64, String::new(), None);
            let rd = |d: &[u8], j: &mut usize| -> u64 {
                let (mut v, mut s) = (0u64, 0);
                loop {
                    let b = d[*j];
                    *j += 1;
                    v |= ((b & 0x7f) as u64) << s;
                    if b < 0x80 {
                        return v;
                    }
                    s += 7;
                }
            };
            while j < data.len() {
                let key = rd(data, &mut j);
                match (key >> 3, key & 7) {
                    (1, 1) => j += 8,
                    (2, 0) => step = rd(data, &mut j) as i64,
                    (3, 2) => {
                        let n = rd(data, &mut j) as usize;
                        assert_eq!(&data[j..j + n], b"brain.Event:2");
                        version = true;
                        j += n;
                    }
                    (5, 2) => {
                        let n = rd(data, &mut j) as usize;
                        let summary = &data[j..j + n];
                        j += n;
                        let mut k = 0;
                        assert_eq!(rd(summary, &mut k), (1 << 3) | 2);
                        let vn = rd(summary, &mut k) as usize;
                        let value = &summary[k..k + vn];
                        let mut m = 0;
                        while m < value.len() {
                            let key = rd(value, &mut m);
                            match key {
                                x if x == (1 << 3) | 2 => {
                                    let tn = rd(value, &mut m) as usize;
                                    tag = String::from_utf8(value[m..m + tn].to_vec()).unwrap();
                                    m += tn;
                                }
                                x if x == (2 << 3) | 5 => {
                                    val = Some(f32::from_le_bytes(
                                        value[m..m + 4].try_into().unwrap(),
                                    ));
                                    m += 4;
                                }
                                other => panic!("unexpected value field {other}"),
                            }
                        }
                    }
                    other => panic!("unexpected event field {other:?}"),
                }
            }
            if let Some(v) = val {
                out.push((tag, step, v));
            }
        }
        (version, out)
    }

    #[test]
    fn a_run_directory_becomes_an_event_file_of_its_scalars() {
        let dir = std::env::temp_dir().join(format!("bsp-tfevents-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("metrics.jsonl"),
            "{\"update\":1,\"step\":1000,\"critic_loss\":0.5,\"episodic_return\":null,\"task_mix\":{\"walker-run\":4}}\n\
             {\"round\":2,\"loss\":-1.25}\n{\"update\":3,\"step\":30",
        )
        .unwrap();
        std::fs::write(
            dir.join("eval.csv"),
            "step,mean,return_0\n0,12.5,12.5\n1000,300.0,300.0\n",
        )
        .unwrap();
        let path = export_run(&dir).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let (version, got) = decode(&bytes);
        assert!(version, "the first event names the file version");
        // Within a line, fields in key order (serde_json's map); lines in file order.
        let want: Vec<(String, i64, f32)> = vec![
            ("critic_loss".into(), 1000, 0.5),
            ("task_mix/walker-run".into(), 1000, 4.0),
            ("update".into(), 1000, 1.0),
            ("loss".into(), 2, -1.25),
            ("round".into(), 2, 2.0),
            ("eval/mean_return".into(), 0, 12.5),
            ("eval/mean_return".into(), 1000, 300.0),
        ];
        assert_eq!(got, want, "null fields and the cut last line are skipped");
        // The same logs give the same bytes (no clock in the file).
        assert_eq!(std::fs::read(export_run(&dir).unwrap()).unwrap(), bytes);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! `dexflow mcap info` and `dexflow mcap recover` on recordings written with the mcap crate:
//! complete, truncated at many points (as by a recorder killed with SIGKILL), and not MCAP at all.

#[path = "../src/mcap_tools.rs"]
mod mcap_tools;

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, Compression, Summary, WriteOptions};

/// 2025-06-01T12:00:00Z.
const START_NS: u64 = 1_748_779_200_000_000_000;
const SECONDS: u64 = 10;

const CHEST: &str = "/dexcap-capture/rig/chest";
const CAMERA: &str = "/dexcap-capture/rig/camera";
const ACTION: &str = "/policy/action";

/// A channel of the test recording: messages every `period_ns` for ten seconds.
struct Stream {
    topic: &'static str,
    schema: &'static str,
    schema_encoding: &'static str,
    message_encoding: &'static str,
    period_ns: u64,
    payload_len: usize,
    drops: u64,
    rate: &'static str,
    count: u64,
}

const STREAMS: [Stream; 3] = [
    Stream {
        topic: CHEST,
        schema: "foxglove.PoseInFrame",
        schema_encoding: "protobuf",
        message_encoding: "protobuf",
        period_ns: 10_000_000,
        payload_len: 48,
        drops: 0,
        rate: "100.0",
        count: 1000,
    },
    Stream {
        topic: CAMERA,
        schema: "foxglove.RawImage",
        schema_encoding: "protobuf",
        message_encoding: "protobuf",
        period_ns: 33_333_333,
        payload_len: 200,
        drops: 3,
        rate: "30.0",
        count: 300,
    },
    Stream {
        topic: ACTION,
        schema: "dexflow.ActionChunk",
        schema_encoding: "jsonschema",
        message_encoding: "json",
        period_ns: 100_000_000,
        payload_len: 0, // JSON text, see `payload`
        drops: 12,
        rate: "10.0",
        count: 100,
    },
];

const ATTACHMENTS: [(&str, &str); 2] = [
    ("graph.yaml", "application/yaml"),
    ("calibration.json", "application/json"),
];
/// Attached halfway through the recording, so some truncations lose it.
const LATE_ATTACHMENT: &str = "robot.urdf";

static COUNTER: AtomicU32 = AtomicU32::new(0);

/// A fresh directory under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!(
            "dexflow-mcap-tools-{}-{n}-{name}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        Self(dir)
    }

    fn file(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let path = self.0.join(name);
        std::fs::write(&path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Deterministic payload bytes: noise (so chunks do not compress away) of a known length.
fn payload(stream: usize, sequence: u32) -> Vec<u8> {
    if STREAMS[stream].message_encoding == "json" {
        return format!(
            "{{\"seq\":{sequence},\"horizon\":16,\"actions\":[{}]}}",
            (0..8)
                .map(|i| format!("{:.3}", f64::from(sequence * 8 + i) * 0.001))
                .collect::<Vec<_>>()
                .join(",")
        )
        .into_bytes();
    }
    let mut x = (u64::from(sequence) + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (stream as u64 + 1);
    (0..STREAMS[stream].payload_len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

/// A recording like the recorder's: `dexflow` metadata, attachments, three channels at known
/// rates in small chunks, a late attachment, and `dexflow.drops` at the end.
fn recording(compression: Compression) -> Vec<u8> {
    let mut writer = WriteOptions::new()
        .compression(Some(compression))
        .chunk_size(Some(4096))
        .profile("dexflow")
        .create(Cursor::new(Vec::new()))
        .expect("writer");
    writer
        .write_metadata(&Metadata {
            name: "dexflow".into(),
            metadata: BTreeMap::from([
                ("graph".to_string(), "capture".to_string()),
                ("host".to_string(), "rig".to_string()),
                ("dexflow_version".to_string(), "0.1.0".to_string()),
                ("start_time".to_string(), "2025-06-01T12:00:00Z".to_string()),
                ("start_ns".to_string(), START_NS.to_string()),
            ]),
        })
        .expect("metadata");

    let mut channel_ids = Vec::new();
    for s in &STREAMS {
        let schema_data = if s.schema_encoding == "jsonschema" {
            br#"{"type":"object","properties":{"seq":{"type":"integer"}}}"#.to_vec()
        } else {
            format!("fake FileDescriptorSet for {}", s.schema).into_bytes()
        };
        let schema = writer
            .add_schema(s.schema, s.schema_encoding, &schema_data)
            .expect("schema");
        let node = s.topic.rsplit('/').next().unwrap_or("x");
        let metadata = BTreeMap::from([
            ("dexflow.type".to_string(), format!("{}.v1", s.schema)),
            ("dexflow.stream".to_string(), format!("{node}/out")),
        ]);
        channel_ids.push(
            writer
                .add_channel(schema, s.topic, s.message_encoding, &metadata)
                .expect("channel"),
        );
    }
    for (name, media_type) in ATTACHMENTS {
        writer
            .attach(&Attachment {
                log_time: START_NS,
                create_time: START_NS,
                name: name.into(),
                media_type: media_type.into(),
                data: Cow::Owned(format!("contents of {name}\n").into_bytes()),
            })
            .expect("attachment");
    }

    // All messages, in log time order.
    let mut events: Vec<(u64, usize, u32)> = Vec::new();
    for (i, s) in STREAMS.iter().enumerate() {
        for seq in 0..s.count as u32 {
            events.push((START_NS + u64::from(seq) * s.period_ns, i, seq));
        }
    }
    events.sort();
    let halfway = START_NS + SECONDS * 1_000_000_000 / 2;
    let mut attached_late = false;
    for (log_time, stream, sequence) in events {
        if !attached_late && log_time >= halfway {
            writer
                .attach(&Attachment {
                    log_time,
                    create_time: log_time,
                    name: LATE_ATTACHMENT.into(),
                    media_type: "application/xml".into(),
                    data: Cow::Borrowed(b"<robot name=\"rig\"/>\n"),
                })
                .expect("attachment");
            attached_late = true;
        }
        writer
            .write_to_known_channel(
                &MessageHeader {
                    channel_id: channel_ids[stream],
                    sequence,
                    log_time,
                    publish_time: log_time + 1_000,
                },
                &payload(stream, sequence),
            )
            .expect("message");
    }
    let mut drops: BTreeMap<String, String> = STREAMS
        .iter()
        .map(|s| (s.topic.to_string(), s.drops.to_string()))
        .collect();
    drops.insert(
        "total".into(),
        STREAMS.iter().map(|s| s.drops).sum::<u64>().to_string(),
    );
    writer
        .write_metadata(&Metadata {
            name: "dexflow.drops".into(),
            metadata: drops,
        })
        .expect("metadata");
    writer.finish().expect("finish");
    writer.into_inner().into_inner()
}

fn info_of(path: &Path) -> String {
    let mut out = Vec::new();
    mcap_tools::info(path, &mut out).unwrap_or_else(|e| panic!("info {}: {e:#}", path.display()));
    String::from_utf8(out).expect("info prints UTF-8")
}

/// The whitespace-separated cells of the table row for `topic`.
fn row<'a>(info: &'a str, topic: &str) -> Vec<&'a str> {
    info.lines()
        .map(|line| line.split_whitespace().collect::<Vec<_>>())
        .find(|cells| cells.first() == Some(&topic))
        .unwrap_or_else(|| panic!("no row for {topic} in\n{info}"))
}

/// A message as compared between files.
type Msg = (String, u32, u64, u64, Vec<u8>);

fn messages(bytes: &[u8]) -> Vec<Msg> {
    mcap::MessageStream::new(bytes)
        .expect("message stream")
        .map(|m| {
            let m = m.expect("every message reads back");
            (
                m.channel.topic.clone(),
                m.sequence,
                m.log_time,
                m.publish_time,
                m.data.into_owned(),
            )
        })
        .collect()
}

#[test]
fn info_describes_a_complete_recording() {
    for (compression, name) in [(Compression::Zstd, "zstd"), (Compression::Lz4, "lz4")] {
        let dir = TempDir::new(&format!("complete-{name}"));
        let path = dir.file("rec.mcap", &recording(compression));
        let info = info_of(&path);

        for s in &STREAMS {
            assert_eq!(
                row(&info, s.topic),
                [
                    s.topic,
                    s.schema,
                    s.message_encoding,
                    &s.count.to_string(),
                    s.rate,
                    &s.drops.to_string()
                ],
                "{info}"
            );
        }
        // Sorted by topic.
        let chest = info.find(CHEST).expect("chest row");
        let camera = info.find(CAMERA).expect("camera row");
        let action = info.find(ACTION).expect("action row");
        assert!(camera < chest && chest < action, "{info}");

        assert!(info.contains("status:       complete"), "{info}");
        assert!(
            !info.to_lowercase().contains("truncated"),
            "a complete file is not truncated:\n{info}"
        );
        assert!(info.contains("messages:     1400"), "{info}");
        assert!(info.contains(&format!("compression:  {name} (")), "{info}");
        assert!(
            info.contains("start:        2025-06-01T12:00:00.000000000Z"),
            "{info}"
        );
        assert!(info.contains("drops:        15 samples"), "{info}");
        for (attachment, media_type) in ATTACHMENTS {
            assert!(
                info.lines()
                    .any(|l| l.contains(attachment) && l.contains(media_type)),
                "{info}"
            );
        }
        assert!(info.contains(LATE_ATTACHMENT), "{info}");
        assert!(
            info.lines().any(|l| l.trim_start().starts_with("dexflow:")
                && l.contains("graph=capture")
                && l.contains("host=rig")),
            "{info}"
        );
        assert!(
            info.lines()
                .any(|l| l.trim_start().starts_with("dexflow.drops:") && l.contains("total=15")),
            "{info}"
        );
    }
}

#[test]
fn recover_copies_a_complete_recording_whole() {
    let dir = TempDir::new("recover-complete");
    let bytes = recording(Compression::Lz4);
    let input = dir.file("rec.mcap", &bytes);
    let output = dir.0.join("rec.recovered.mcap");
    let mut printed = Vec::new();
    let report = mcap_tools::recover(&input, &output, &mut printed).expect("recover");
    assert!(report.input_complete, "{report:?}");
    assert_eq!(report.unreadable_bytes, 0);
    assert_eq!(report.unreadable_reason, None);
    assert!(report.damaged.is_empty(), "{report:?}");
    assert_eq!(report.messages, 1400);
    assert_eq!(report.attachments, 3);
    assert_eq!(report.metadata, 2);

    let recovered = std::fs::read(&output).expect("output");
    assert_eq!(messages(&recovered), messages(&bytes));
    let summary = Summary::read(&recovered)
        .expect("summary")
        .expect("has summary");
    assert_eq!(summary.stats.expect("statistics").message_count, 1400);
    assert!(
        summary
            .chunk_indexes
            .iter()
            .all(|c| c.compression == "zstd")
    );
    let text = String::from_utf8(printed).expect("UTF-8");
    assert!(text.contains("messages:     1400"), "{text}");

    // The output is never overwritten.
    let err = mcap_tools::recover(&input, &output, &mut Vec::new()).expect_err("output exists");
    assert!(
        format!("{err:#}").contains(&output.display().to_string()),
        "{err:#}"
    );
}

/// Where to cut the complete file, and what survives: the messages of the chunks that end
/// before the cut, and the attachments and metadata records that end before it.
struct Truncation {
    label: &'static str,
    at: usize,
    /// Exact unreadable tail, when it is known from the cut alone.
    unreadable: Option<u64>,
}

#[test]
fn truncated_recordings_are_reported_and_recovered() {
    for compression in [Compression::Zstd, Compression::Lz4] {
        let bytes = recording(compression);
        let summary = Summary::read(&bytes)
            .expect("summary")
            .expect("has summary");
        let footer = mcap::read::footer(&bytes).expect("footer");
        let all = messages(&bytes);

        let mut chunks = summary.chunk_indexes.clone();
        chunks.sort_by_key(|c| c.chunk_start_offset);
        assert!(chunks.len() > 10, "the test wants many chunks");
        let end = |c: &mcap::records::ChunkIndex| (c.chunk_start_offset + c.chunk_length) as usize;
        let k = chunks.len() / 2;
        let mid = &chunks[k];
        let late = summary
            .attachment_indexes
            .iter()
            .find(|a| a.name == LATE_ATTACHMENT)
            .expect("late attachment");

        let cuts = [
            Truncation {
                label: "inside the header",
                at: 12,
                unreadable: Some(4),
            },
            Truncation {
                label: "in the first message chunk",
                at: chunks[1].chunk_start_offset as usize + 100,
                unreadable: Some(100),
            },
            Truncation {
                label: "in the middle of a chunk",
                at: mid.chunk_start_offset as usize + mid.chunk_length as usize / 2,
                unreadable: Some(mid.chunk_length / 2),
            },
            Truncation {
                label: "right after a chunk",
                at: end(mid),
                unreadable: Some(0),
            },
            Truncation {
                label: "in the message index after a chunk",
                at: end(mid) + 5,
                unreadable: Some(5),
            },
            Truncation {
                label: "in the late attachment",
                at: late.offset as usize + 30,
                unreadable: Some(30),
            },
            Truncation {
                label: "in the last chunk",
                at: end(&chunks[chunks.len() - 1]) - 3,
                unreadable: Some(chunks[chunks.len() - 1].chunk_length - 3),
            },
            Truncation {
                label: "in the summary",
                at: footer.summary_start as usize + 20,
                unreadable: None,
            },
            Truncation {
                label: "in the footer",
                // Footer record (29 bytes) and end magic (8): 25 of them are cut off.
                at: bytes.len() - 12,
                unreadable: Some(25),
            },
        ];

        for cut in cuts {
            let context = format!("{compression:?}, cut {} at byte {}", cut.label, cut.at);
            let dir = TempDir::new("truncated");
            let input = dir.file("rec.mcap", &bytes[..cut.at]);

            // What a reader of the complete file says survives the cut.
            let complete: Vec<_> = chunks.iter().filter(|c| end(c) <= cut.at).collect();
            let expected_count: usize = complete
                .iter()
                .map(|c| summary.stream_chunk(&bytes, c).expect("chunk").count())
                .sum();
            let expected = &all[..expected_count];
            let first_chunk_complete = end(&chunks[0]) <= cut.at;
            let drops_kept = summary
                .metadata_indexes
                .iter()
                .any(|m| m.name == "dexflow.drops" && (m.offset + m.length) as usize <= cut.at);

            // info: no panic, says truncated, counts what the complete chunks hold.
            let info = info_of(&input);
            assert!(info.contains("TRUNCATED"), "{context}:\n{info}");
            assert!(
                info.contains(&format!(
                    "dexflow mcap recover {} {}",
                    input.display(),
                    dir.0.join("rec.recovered.mcap").display()
                )),
                "{context}:\n{info}"
            );
            if first_chunk_complete {
                for s in &STREAMS {
                    let n = expected.iter().filter(|m| m.0 == s.topic).count();
                    let cells = row(&info, s.topic);
                    assert_eq!(cells[3], n.to_string(), "{context}:\n{info}");
                    let drops = if drops_kept {
                        s.drops.to_string()
                    } else {
                        "-".to_string()
                    };
                    assert_eq!(cells[5], drops, "{context}:\n{info}");
                }
            }
            if !drops_kept {
                assert!(
                    info.contains("the recorder did not finish"),
                    "{context}:\n{info}"
                );
            }

            // recover: a valid file with exactly the messages of the complete chunks.
            let output = dir.0.join("out.mcap");
            let mut printed = Vec::new();
            let report = mcap_tools::recover(&input, &output, &mut printed)
                .unwrap_or_else(|e| panic!("{context}: {e:#}"));
            let recovered = std::fs::read(&output).expect("output");
            assert_eq!(messages(&recovered), expected, "{context}");
            assert_eq!(report.messages, expected_count as u64, "{context}");
            assert!(!report.input_complete, "{context}");
            assert!(report.damaged.is_empty(), "{context}: {report:?}");
            if let Some(unreadable) = cut.unreadable {
                assert_eq!(report.unreadable_bytes, unreadable, "{context}: {report:?}");
            } else {
                assert!(report.unreadable_bytes <= 20, "{context}: {report:?}");
            }
            for s in &STREAMS {
                let n = expected.iter().filter(|m| m.0 == s.topic).count() as u64;
                let got = report
                    .channels
                    .iter()
                    .find(|c| c.topic == s.topic)
                    .map_or(0, |c| c.messages);
                assert_eq!(got, n, "{context}: {report:?}");
            }

            let out_summary = Summary::read(&recovered)
                .unwrap_or_else(|e| panic!("{context}: {e}"))
                .unwrap_or_else(|| panic!("{context}: the output has a summary"));
            let stats = out_summary.stats.as_ref().expect("statistics");
            assert_eq!(stats.message_count, expected_count as u64, "{context}");
            assert!(
                out_summary
                    .chunk_indexes
                    .iter()
                    .all(|c| c.compression == "zstd"),
                "{context}"
            );

            // Channels keep their IDs, schemas and metadata.
            let expected_channels = if first_chunk_complete { 3 } else { 0 };
            assert_eq!(out_summary.channels.len(), expected_channels, "{context}");
            for (id, channel) in &out_summary.channels {
                let original = &summary.channels[id];
                assert_eq!(channel.topic, original.topic, "{context}");
                assert_eq!(channel.metadata, original.metadata, "{context}");
                assert_eq!(
                    channel.message_encoding, original.message_encoding,
                    "{context}"
                );
                assert_eq!(channel.schema, original.schema, "{context}");
            }

            // Attachments and metadata that ended before the cut are all there.
            let kept_attachments: Vec<_> = summary
                .attachment_indexes
                .iter()
                .filter(|a| (a.offset + a.length) as usize <= cut.at)
                .collect();
            assert_eq!(
                out_summary.attachment_indexes.len(),
                kept_attachments.len(),
                "{context}"
            );
            for (got, want) in out_summary.attachment_indexes.iter().zip(&kept_attachments) {
                let got = mcap::read::attachment(&recovered, got).expect("attachment");
                let want = mcap::read::attachment(&bytes, want).expect("attachment");
                assert_eq!(got, want, "{context}");
            }
            let kept_metadata: Vec<_> = summary
                .metadata_indexes
                .iter()
                .filter(|m| (m.offset + m.length) as usize <= cut.at)
                .collect();
            assert_eq!(
                out_summary.metadata_indexes.len(),
                kept_metadata.len(),
                "{context}"
            );
            for (got, want) in out_summary.metadata_indexes.iter().zip(&kept_metadata) {
                assert_eq!(
                    mcap::read::metadata(&recovered, got).expect("metadata"),
                    mcap::read::metadata(&bytes, want).expect("metadata"),
                    "{context}"
                );
            }

            // The recovered file is complete for `info` too.
            let info = info_of(&output);
            assert!(
                info.contains("status:       complete"),
                "{context}:\n{info}"
            );
            assert!(
                info.contains(&format!("messages:     {expected_count}")),
                "{context}:\n{info}"
            );
            let text = String::from_utf8(printed).expect("UTF-8");
            assert!(text.contains("unreadable:"), "{context}:\n{text}");
        }
    }
}

#[test]
fn a_file_that_is_not_mcap_is_rejected_by_name() {
    let dir = TempDir::new("not-mcap");
    for (name, bytes) in [
        ("notes.mcap", &b"this is not an MCAP file at all\n"[..]),
        ("empty.mcap", &b""[..]),
    ] {
        let path = dir.file(name, bytes);
        let err = mcap_tools::info(&path, &mut Vec::new()).expect_err("not MCAP");
        let text = format!("{err:#}");
        assert!(text.contains(&path.display().to_string()), "{text}");
        assert!(text.contains("not an MCAP file"), "{text}");

        let output = dir.0.join(format!("{name}.out"));
        let err = mcap_tools::recover(&path, &output, &mut Vec::new()).expect_err("not MCAP");
        let text = format!("{err:#}");
        assert!(text.contains(&path.display().to_string()), "{text}");
        assert!(text.contains("not an MCAP file"), "{text}");
        assert!(!output.exists(), "no output is left behind");
    }
}

#[test]
fn info_works_without_statistics_or_message_indexes() {
    let mut writer = WriteOptions::new()
        .chunk_size(Some(1024))
        .emit_statistics(false)
        .emit_message_indexes(false)
        .create(Cursor::new(Vec::new()))
        .expect("writer");
    let channel = writer
        .add_channel(0, "/raw", "application/octet-stream", &BTreeMap::new())
        .expect("channel");
    for sequence in 0..250u32 {
        let header = MessageHeader {
            channel_id: channel,
            sequence,
            log_time: START_NS + u64::from(sequence) * 20_000_000,
            publish_time: 0,
        };
        writer
            .write_to_known_channel(&header, &payload(0, sequence))
            .expect("message");
    }
    writer.finish().expect("finish");
    let bytes = writer.into_inner().into_inner();

    let dir = TempDir::new("no-stats");
    let info = info_of(&dir.file("raw.mcap", &bytes));
    assert!(info.contains("status:       complete"), "{info}");
    assert!(info.contains("messages:     250"), "{info}");
    assert_eq!(
        row(&info, "/raw"),
        ["/raw", "-", "application/octet-stream", "250", "50.0", "-"],
        "{info}"
    );
}

//! `launcher traffic`: per edge and message kind, count, bytes and latency from the
//! processes' JSON logs (events of target `traffic`).

use anyhow::Context;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

#[derive(Default)]
struct Edge {
    count: u64,
    bytes: u64,
    latency_us: Vec<u64>,
}

/// The table, as text.
pub fn table(run_dir: &Path) -> anyhow::Result<String> {
    let mut edges: BTreeMap<(String, String, String), Edge> = BTreeMap::new();
    let mut sent_bytes: BTreeMap<(String, String, String), u64> = BTreeMap::new();
    for entry in
        std::fs::read_dir(run_dir).with_context(|| format!("reading {}", run_dir.display()))?
    {
        let path = entry?.path();
        if path.extension().is_none_or(|e| e != "log") {
            continue;
        }
        for line in std::fs::read_to_string(&path)?.lines() {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
                continue;
            };
            if v["target"] != "traffic" {
                continue;
            }
            let f = &v["fields"];
            let key = (
                f["sender"].as_str().unwrap_or("?").to_string(),
                f["receiver"].as_str().unwrap_or("?").to_string(),
                f["kind"].as_str().unwrap_or("?").to_string(),
            );
            match f["message"].as_str() {
                Some("recv") => {
                    let e = edges.entry(key).or_default();
                    e.count += 1;
                    e.bytes += f["bytes"].as_u64().unwrap_or(0);
                    e.latency_us.push(f["latency_us"].as_u64().unwrap_or(0));
                }
                Some("send") => {
                    *sent_bytes.entry(key).or_default() += f["bytes"].as_u64().unwrap_or(0)
                }
                _ => {}
            }
        }
    }
    if edges.is_empty() {
        anyhow::bail!(
            "no traffic events in {}: run with RUST_LOG=info,traffic=debug",
            run_dir.display()
        );
    }
    let mut out = String::new();
    writeln!(
        out,
        "{:<10} {:<10} {:<12} {:>9} {:>12} {:>10} {:>10}",
        "sender", "receiver", "kind", "count", "bytes", "p50 µs", "p99 µs"
    )?;
    for ((from, to, kind), mut e) in edges {
        e.latency_us.sort_unstable();
        let q = |p: f64| e.latency_us[((e.latency_us.len() - 1) as f64 * p).round() as usize];
        writeln!(
            out,
            "{from:<10} {to:<10} {kind:<12} {:>9} {:>12} {:>10} {:>10}",
            e.count,
            e.bytes,
            q(0.5),
            q(0.99)
        )?;
    }
    Ok(out)
}

//! The paper's figures, drawn from a run folder's recorded files alone (SVG).
//!
//! A figure is a list of named series over steps plus the steps of topology events; each
//! scenario kind maps its recorded columns onto figures ([`satellite_figures`]), so the
//! next scenario's figures are one more such function.

use anyhow::Context;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One figure: title, axis labels, series `(label, points)`, event steps, log scale.
pub struct Figure {
    /// File name in the run folder.
    pub file: String,
    /// Caption.
    pub title: String,
    /// Y axis label with unit.
    pub y_desc: String,
    /// Series.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
    /// Steps at which the topology changed.
    pub events: Vec<f64>,
    /// Logarithmic y axis.
    pub log_y: bool,
    /// A horizontal reference line (value, label).
    pub reference: Option<(f64, String)>,
}

/// Rows of `trajectories.csv` by column name.
pub struct Trajectories {
    /// Column names after `step,agent`.
    pub columns: Vec<String>,
    /// `agent -> [(step, values)]`.
    pub by_agent: BTreeMap<u32, Vec<(u32, Vec<f64>)>>,
}

/// Read `trajectories.csv`.
pub fn read_trajectories(dir: &Path) -> anyhow::Result<Trajectories> {
    let path = dir.join("trajectories.csv");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .context("empty trajectories.csv")?
        .split(',')
        .map(String::from)
        .collect();
    anyhow::ensure!(
        header.len() > 2 && header[0] == "step" && header[1] == "agent",
        "{}: header must start with step,agent",
        path.display()
    );
    let mut by_agent: BTreeMap<u32, Vec<(u32, Vec<f64>)>> = BTreeMap::new();
    for (n, l) in lines.enumerate() {
        let f: Vec<&str> = l.split(',').collect();
        if f.len() != header.len() {
            // A line cut short by a crash: everything before it is kept.
            tracing::warn!(
                line = n + 2,
                "skipping an incomplete row of trajectories.csv"
            );
            continue;
        }
        let step = f[0]
            .parse()
            .with_context(|| format!("{}: line {}: step", path.display(), n + 2))?;
        let agent = f[1]
            .parse()
            .with_context(|| format!("{}: line {}: agent", path.display(), n + 2))?;
        let vals = f[2..]
            .iter()
            .map(|v| v.parse::<f64>())
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("{}: line {}", path.display(), n + 2))?;
        by_agent.entry(agent).or_default().push((step, vals));
    }
    Ok(Trajectories {
        columns: header[2..].to_vec(),
        by_agent,
    })
}

fn column(t: &Trajectories, name: &str) -> anyhow::Result<usize> {
    t.columns
        .iter()
        .position(|c| c == name)
        .with_context(|| format!("trajectories.csv has no column {name}"))
}

/// The satellite figures: θ_i − θ_ref in degrees (paper Fig. 1), radii in km (Fig. 2),
/// and the cost parts over steps.
pub fn satellite_figures(
    t: &Trajectories,
    summary: &serde_json::Value,
    relative_to: u32,
) -> anyhow::Result<Vec<Figure>> {
    let (ci, ri) = (column(t, "theta")?, column(t, "r")?);
    let events: Vec<f64> = summary["events"]
        .as_array()
        .map(|a| a.iter().filter_map(|e| e["step"].as_f64()).collect())
        .unwrap_or_default();
    let reference: BTreeMap<u32, f64> = t
        .by_agent
        .get(&relative_to)
        .with_context(|| format!("--relative-to {relative_to}: no such agent in the run"))?
        .iter()
        .map(|(s, v)| (*s, v[ci]))
        .collect();
    let mut theta = Vec::new();
    let mut radius = Vec::new();
    for (a, rows) in &t.by_agent {
        theta.push((
            format!("θ{a} − θ{relative_to}"),
            rows.iter()
                .filter_map(|(s, v)| {
                    reference
                        .get(s)
                        .map(|r| (*s as f64, (v[ci] - r).to_degrees()))
                })
                .collect(),
        ));
        radius.push((
            format!("agent {a}"),
            rows.iter().map(|(s, v)| (*s as f64, v[ri] / 1e3)).collect(),
        ));
    }
    let r0 = t
        .by_agent
        .values()
        .next()
        .and_then(|rows| rows.first())
        .map(|(_, v)| v[ri] / 1e3);
    let per_step = summary["per_step"].as_array().cloned().unwrap_or_default();
    // Zero (an omitted change penalty) has no place on a log axis: those steps are gaps.
    let part = |k: &str| -> Vec<(f64, f64)> {
        per_step
            .iter()
            .filter_map(|r| Some((r["step"].as_f64()?, r["cost"][k].as_f64()?)))
            .filter(|(_, v)| *v > 0.0)
            .collect()
    };
    Ok(vec![
        Figure {
            file: "theta_rel.svg".into(),
            title: format!("Relative angular positions (reference: agent {relative_to})"),
            y_desc: format!("θi − θ{relative_to} (degrees)"),
            series: theta,
            events: events.clone(),
            log_y: false,
            reference: None,
        },
        Figure {
            file: "radius.svg".into(),
            title: "Orbital radii".into(),
            y_desc: "ri (km)".into(),
            series: radius,
            events: events.clone(),
            log_y: false,
            reference: r0.map(|r| (r, "initial radius".into())),
        },
        Figure {
            file: "cost.svg".into(),
            title: "Cost parts (sum over agents)".into(),
            y_desc: "cost".into(),
            series: vec![
                ("tracking".into(), part("tracking")),
                ("cooperation".into(), part("cooperation")),
                ("change".into(), part("change")),
            ],
            events,
            log_y: true,
            reference: None,
        },
    ])
}

const COLORS: [RGBColor; 6] = [
    RGBColor(0x1E, 0x90, 0xFF),
    RGBColor(0x32, 0xCD, 0x32),
    RGBColor(0xFF, 0xA5, 0x00),
    RGBColor(0xFF, 0x63, 0x47),
    RGBColor(0x93, 0x70, 0xDB),
    RGBColor(0x20, 0xB2, 0xAA),
];

fn bounds(f: &Figure) -> (f64, f64, f64, f64) {
    let pts = f.series.iter().flat_map(|(_, p)| p.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if let Some((r, _)) = &f.reference {
        y0 = y0.min(*r);
        y1 = y1.max(*r);
    }
    if !x0.is_finite() {
        return (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if f.log_y {
        (x0, x1, y0.max(1e-16), (y1 * 2.0).max(y0 * 10.0))
    } else {
        let pad = ((y1 - y0) * 0.05).max(1e-9 * y1.abs().max(1.0));
        (x0, x1, y0 - pad, y1 + pad)
    }
}

/// Draw one figure into `dir`.
pub fn draw(f: &Figure, dir: &Path) -> anyhow::Result<PathBuf> {
    let path = dir.join(&f.file);
    let root = SVGBackend::new(&path, (960, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (x0, x1, y0, y1) = bounds(f);
    let mut b = ChartBuilder::on(&root);
    b.caption(&f.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(84);
    macro_rules! body {
        ($chart:expr) => {{
            let mut c = $chart;
            let fmt = |v: &f64| {
                if f.log_y {
                    format!("{v:.0e}")
                } else {
                    format!("{v}")
                }
            };
            c.configure_mesh()
                .x_desc("t (time steps)")
                .y_desc(f.y_desc.as_str())
                .y_label_formatter(&fmt)
                .draw()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            for &e in &f.events {
                c.draw_series(DashedLineSeries::new(
                    vec![(e, y0), (e, y1)],
                    6,
                    4,
                    BLACK.mix(0.6).stroke_width(1),
                ))
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(format!("topology change (t = {e})"))
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.6)));
            }
            if let Some((r, label)) = &f.reference {
                c.draw_series(DashedLineSeries::new(
                    vec![(x0, *r), (x1, *r)],
                    2,
                    3,
                    RGBColor(128, 128, 128).stroke_width(2),
                ))
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(label.as_str())
                .legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(128, 128, 128))
                });
            }
            for (k, (label, pts)) in f.series.iter().enumerate() {
                let color = COLORS[k % COLORS.len()];
                c.draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
                    .map_err(|e| anyhow::anyhow!("{e}"))?
                    .label(label.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                    });
            }
            c.configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }};
    }
    if f.log_y {
        body!(b
            .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
            .map_err(|e| anyhow::anyhow!("{e}"))?);
    } else {
        body!(b
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| anyhow::anyhow!("{e}"))?);
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    drop(root);
    Ok(path)
}

/// Draw all figures of the run in `dir` from its files; returns their paths.
pub fn plot_run(dir: &Path, relative_to: u32) -> anyhow::Result<Vec<PathBuf>> {
    let t = read_trajectories(dir)?;
    let spath = dir.join("summary.json");
    let summary: serde_json::Value = if spath.exists() {
        let text = std::fs::read_to_string(&spath)
            .with_context(|| format!("reading {}", spath.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is malformed", spath.display()))?
    } else {
        // A run still going (or killed) has no summary yet; its per-step records do.
        let lines = std::fs::read_to_string(dir.join("steps.jsonl")).with_context(|| {
            format!("{} has neither summary.json nor steps.jsonl", dir.display())
        })?;
        let per_step: Vec<serde_json::Value> = lines
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect();
        serde_json::json!({ "events": [], "per_step": per_step })
    };
    let figures = satellite_figures(&t, &summary, relative_to)?;
    figures.iter().map(|f| draw(f, dir)).collect()
}

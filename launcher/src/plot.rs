//! The paper's figures, drawn from a run folder's recorded files alone (SVG).
//!
//! A figure is a list of named series plus the steps of topology events and, for maps,
//! filled shapes (obstacles); each scenario kind maps its recorded columns onto figures
//! ([`satellite_figures`], [`narrow_path_figures`]), and [`plot_run`] picks the kind from
//! the run's resolved scenario.

use anyhow::Context;
use dyncoop_protocol::scenario::{NarrowPathSpec, QuadrotorSpec, TaskSpec};
use dyncoop_protocol::Scenario;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One figure: title, axis labels, series `(label, points)`, event steps, log scale.
pub struct Figure {
    /// File name in the run folder.
    pub file: String,
    /// Caption.
    pub title: String,
    /// X axis label with unit.
    pub x_desc: String,
    /// Y axis label with unit.
    pub y_desc: String,
    /// Series.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
    /// Events (topology changes, task switches): step and what happened.
    pub events: Vec<(f64, String)>,
    /// Logarithmic y axis.
    pub log_y: bool,
    /// A horizontal reference line (value, label).
    pub reference: Option<(f64, String)>,
    /// Regions drawn under the series; shapes with the same label share a legend entry.
    pub shapes: Vec<Shape>,
    /// Fixed axis ranges `(x0, x1, y0, y1)` instead of the data's.
    pub view: Option<(f64, f64, f64, f64)>,
}

/// A closed polygon drawn filled or as a dashed outline.
pub struct Shape {
    /// Legend label.
    pub label: String,
    /// The polygon.
    pub points: Vec<(f64, f64)>,
    /// Filled (else a dashed outline).
    pub filled: bool,
}

impl Figure {
    /// A figure over time steps with no reference line, shapes or fixed view.
    fn over_steps(file: &str, title: String, y_desc: String) -> Self {
        Self {
            file: file.into(),
            title,
            x_desc: "t (time steps)".into(),
            y_desc,
            series: Vec::new(),
            events: Vec::new(),
            log_y: false,
            reference: None,
            shapes: Vec::new(),
            view: None,
        }
    }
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

fn events_of(summary: &serde_json::Value) -> Vec<(f64, String)> {
    let what = |kind: &str| match kind {
        "switch_task" => "task switch",
        "failure" => "failure",
        _ => "topology change",
    };
    summary["events"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|e| Some((e["step"].as_f64()?, what(e["kind"].as_str()?).into())))
                .collect()
        })
        .unwrap_or_default()
}

/// The cost parts over steps (log scale).
fn cost_figure(summary: &serde_json::Value) -> Figure {
    let per_step = summary["per_step"].as_array().cloned().unwrap_or_default();
    // Zero (an omitted change penalty) has no place on a log axis: those steps are gaps.
    let part = |k: &str| -> Vec<(f64, f64)> {
        per_step
            .iter()
            .filter_map(|r| Some((r["step"].as_f64()?, r["cost"][k].as_f64()?)))
            .filter(|(_, v)| *v > 0.0)
            .collect()
    };
    let mut f = Figure::over_steps(
        "cost.svg",
        "Cost parts (sum over agents)".into(),
        "cost".into(),
    );
    f.series = vec![
        ("tracking".into(), part("tracking")),
        ("cooperation".into(), part("cooperation")),
        ("change".into(), part("change")),
    ];
    f.events = events_of(summary);
    f.log_y = true;
    f
}

/// The satellite figures: θ_i − θ_ref in degrees (paper Fig. 1), the radii as offsets
/// from the reference orbit `r_ref` in km (Fig. 2), and the cost parts over steps.
pub fn satellite_figures(
    t: &Trajectories,
    summary: &serde_json::Value,
    relative_to: u32,
    r_ref: f64,
) -> anyhow::Result<Vec<Figure>> {
    let (ci, ri) = (column(t, "theta")?, column(t, "r")?);
    let events = events_of(summary);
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
            rows.iter()
                .map(|(s, v)| (*s as f64, (v[ri] - r_ref) / 1e3))
                .collect(),
        ));
    }
    let mut th = Figure::over_steps(
        "theta_rel.svg",
        format!("Relative angular positions (reference: agent {relative_to})"),
        format!("θi − θ{relative_to} (degrees)"),
    );
    th.series = theta;
    th.events = events.clone();
    let mut rad = Figure::over_steps(
        "radius.svg",
        format!(
            "Orbital radii, offset from the reference orbit ({:.3} km)",
            r_ref / 1e3
        ),
        "ri − r_ref (km)".into(),
    );
    rad.series = radius;
    rad.events = events;
    rad.reference = Some((0.0, "reference orbit".into()));
    Ok(vec![th, rad, cost_figure(summary)])
}

/// The closed boundary of the wall `(x/a)^e + (y − c)^e = 1`, as a polygon.
fn superellipse(a: f64, c: f64, e: u32) -> Vec<(f64, f64)> {
    let p = 2.0 / e as f64;
    (0..=360)
        .map(|k| {
            let th = (k as f64).to_radians();
            let (sn, cs) = th.sin_cos();
            (
                a * cs.signum() * cs.abs().powf(p),
                c + sn.signum() * sn.abs().powf(p),
            )
        })
        .collect()
}

/// The narrow-path figures: the agents' paths in the plane with the walls (and the
/// reference's narrower walls) as in the paper's figure, the distance between the agents
/// over time with the collision distance, and the cost parts.
pub fn narrow_path_figures(
    t: &Trajectories,
    summary: &serde_json::Value,
    np: &NarrowPathSpec,
) -> anyhow::Result<Vec<Figure>> {
    let (xi, yi) = (column(t, "p_x")?, column(t, "p_y")?);
    let mut paths = Figure::over_steps(
        "paths.svg",
        "Paths through the narrow passage".into(),
        "p_y (m)".into(),
    );
    paths.x_desc = "p_x (m)".into();
    for (a, rows) in &t.by_agent {
        paths.series.push((
            format!("agent {a}"),
            rows.iter().map(|(_, v)| (v[xi], v[yi])).collect(),
        ));
    }
    let (a, e) = (np.wall_half_length, np.wall_exponent);
    for (label, offset, filled) in [
        ("wall", np.wall_offset, true),
        ("wall on the reference", np.reference_wall_offset, false),
    ] {
        for c in [offset, -offset] {
            paths.shapes.push(Shape {
                label: label.into(),
                points: superellipse(a, c, e),
                filled,
            });
        }
    }
    let x_max = paths
        .series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.0.abs()))
        .fold(a, f64::max)
        + 0.5;
    // Across the pathway the interesting scale is its width, so y is zoomed (as the paper).
    let y_max = paths
        .series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.1.abs()))
        .fold(0.0, f64::max)
        .max(np.wall_offset - 1.0)
        * 2.0
        + 0.1;
    paths.view = Some((-x_max, x_max, -y_max, y_max));

    let mut df = distance_figure(t, &[xi, yi], np.collision_distance, summary);
    // Log scale: the approach from tens of metres and the contact at 0.5 m both show.
    df.log_y = true;
    Ok(vec![paths, df, cost_figure(summary)])
}

/// The smallest distance between any two agents' positions (columns `cols`) per step,
/// with the collision distance marked.
fn distance_figure(
    t: &Trajectories,
    cols: &[usize],
    collision: f64,
    summary: &serde_json::Value,
) -> Figure {
    let mut at: BTreeMap<u32, Vec<Vec<f64>>> = BTreeMap::new();
    for rows in t.by_agent.values() {
        for (s, v) in rows {
            at.entry(*s)
                .or_default()
                .push(cols.iter().map(|&c| v[c]).collect());
        }
    }
    let dist: Vec<(f64, f64)> = at
        .iter()
        .filter(|(_, p)| p.len() > 1)
        .map(|(s, p)| {
            let mut d = f64::INFINITY;
            for i in 0..p.len() {
                for j in i + 1..p.len() {
                    let d2: f64 = p[i].iter().zip(&p[j]).map(|(a, b)| (a - b).powi(2)).sum();
                    d = d.min(d2.sqrt());
                }
            }
            (*s as f64, d)
        })
        .collect();
    let mut df = Figure::over_steps(
        "distance.svg",
        "Distance between the agents".into(),
        "min ‖pi − pj‖ (m)".into(),
    );
    df.series = vec![("closest pair".into(), dist)];
    df.reference = Some((collision, "collision distance".into()));
    df.events = events_of(summary);
    df
}

/// The quadrotor figures: each position component over time (the paper's Figs. 4–5),
/// the paths seen from above, the circle's radius and the spread of the agents' centres
/// (their agreement), the smallest distance between two quadrotors, and the cost parts.
pub fn quadrotor_figures(
    t: &Trajectories,
    summary: &serde_json::Value,
    q: &QuadrotorSpec,
) -> anyhow::Result<Vec<Figure>> {
    let cols = [column(t, "z_1")?, column(t, "z_2")?, column(t, "z_3")?];
    let events = events_of(summary);
    let mut figures = Vec::new();
    for (k, &c) in cols.iter().enumerate() {
        let mut f = Figure::over_steps(
            &format!("position_{}.svg", k + 1),
            format!("Position z{} over time", k + 1),
            format!("z{} (m)", k + 1),
        );
        for (a, rows) in &t.by_agent {
            f.series.push((
                format!("agent {a}"),
                rows.iter().map(|(s, v)| (*s as f64, v[c])).collect(),
            ));
        }
        f.events = events.clone();
        figures.push(f);
    }
    let mut top = Figure::over_steps("paths.svg", "Paths seen from above".into(), "z2 (m)".into());
    top.x_desc = "z1 (m)".into();
    for (a, rows) in &t.by_agent {
        top.series.push((
            format!("agent {a}"),
            rows.iter().map(|(_, v)| (v[cols[0]], v[cols[1]])).collect(),
        ));
    }
    figures.push(top);
    // Radius per agent and the largest distance between two agents' centres.
    let mut radius = Figure::over_steps(
        "radius.svg",
        "Circle radius chosen by each agent".into(),
        "r (m)".into(),
    );
    let mut spread = Figure::over_steps(
        "agreement.svg",
        "Agreement on the circle".into(),
        "spread over agents (m)".into(),
    );
    let mut by_agent: BTreeMap<u64, Vec<(f64, f64)>> = BTreeMap::new();
    let (mut r_spread, mut c_spread) = (Vec::new(), Vec::new());
    for rec in summary["per_step"].as_array().into_iter().flatten() {
        let Some(params) = rec["task_parameters"].as_object() else {
            continue;
        };
        let step = rec["step"].as_f64().unwrap_or(f64::NAN);
        let vals: Vec<(u64, Vec<f64>)> = params
            .iter()
            .filter_map(|(id, v)| {
                let v: Vec<f64> = v.as_array()?.iter().filter_map(|x| x.as_f64()).collect();
                Some((id.parse().ok()?, v))
            })
            .filter(|(_, v)| v.len() == 4)
            .collect();
        for (id, v) in &vals {
            by_agent.entry(*id).or_default().push((step, v[0]));
        }
        let mut rs = 0.0f64;
        let mut cs = 0.0f64;
        for (i, (_, a)) in vals.iter().enumerate() {
            for (_, b) in &vals[i + 1..] {
                rs = rs.max((a[0] - b[0]).abs());
                let d2: f64 = (1..4).map(|k| (a[k] - b[k]).powi(2)).sum();
                cs = cs.max(d2.sqrt());
            }
        }
        r_spread.push((step, rs.max(1e-16)));
        c_spread.push((step, cs.max(1e-16)));
    }
    radius.series = by_agent
        .into_iter()
        .map(|(a, p)| (format!("agent {a}"), p))
        .collect();
    radius.reference = Some((q.radius_max, "largest radius".into()));
    spread.series = vec![
        ("radius: max |ri − rj|".into(), r_spread),
        ("centre: max ‖ci − cj‖".into(), c_spread),
    ];
    spread.log_y = true;
    if !radius.series.is_empty() {
        figures.push(radius);
        figures.push(spread);
    }
    figures.push(distance_figure(t, &cols, q.collision_distance, summary));
    figures.push(cost_figure(summary));
    Ok(figures)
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
    if let Some(v) = f.view {
        return v;
    }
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
        (x0, x1, y0.max(1e-16) / 2.0, (y1 * 2.0).max(y0 * 10.0))
    } else {
        let pad = ((y1 - y0) * 0.05).max(1e-9 * y1.abs().max(1.0));
        (x0, x1, y0 - pad, y1 + pad)
    }
}

/// Draw one figure into `dir`.
pub fn draw(f: &Figure, dir: &Path) -> anyhow::Result<PathBuf> {
    let path = dir.join(&f.file);
    let root = SVGBackend::new(&path, (1100, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    // The legend has its own column right of the chart, so it never covers the data.
    let (main, side) = root.split_horizontally(900);
    let mut legend: Vec<(String, ShapeStyle, bool)> = Vec::new();
    let (x0, x1, y0, y1) = bounds(f);
    let mut b = ChartBuilder::on(&main);
    b.caption(&f.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(84);
    macro_rules! body {
        ($chart:expr) => {{
            let mut c = $chart;
            let (xd, yd) = (decimals(x1 - x0), decimals(y1 - y0));
            let fmt = |v: &f64| {
                if f.log_y {
                    log_label(*v)
                } else {
                    tick(*v, yd)
                }
            };
            let xfmt = |v: &f64| tick(*v, xd);
            c.configure_mesh()
                .x_desc(f.x_desc.as_str())
                .y_desc(f.y_desc.as_str())
                .x_label_formatter(&xfmt)
                .y_label_formatter(&fmt)
                .draw()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            for (k, shape) in f.shapes.iter().enumerate() {
                let grey = RGBColor(150, 150, 150);
                let style = if shape.filled {
                    grey.mix(0.5).filled()
                } else {
                    grey.stroke_width(1)
                };
                if shape.filled {
                    let polygon = Polygon::new(shape.points.clone(), style);
                    c.draw_series(std::iter::once(polygon))
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                } else {
                    let outline = DashedLineSeries::new(shape.points.iter().copied(), 4, 3, style);
                    c.draw_series(outline).map_err(|e| anyhow::anyhow!("{e}"))?;
                }
                if f.shapes[..k].iter().all(|other| other.label != shape.label) {
                    legend.push((shape.label.clone(), style, shape.filled));
                }
            }
            for (e, what) in &f.events {
                let e = *e;
                c.draw_series(DashedLineSeries::new(
                    vec![(e, y0), (e, y1)],
                    6,
                    4,
                    BLACK.mix(0.6).stroke_width(1),
                ))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
                legend.push((
                    format!("{what} (t = {e})"),
                    BLACK.mix(0.6).stroke_width(1),
                    false,
                ));
            }
            if let Some((r, label)) = &f.reference {
                c.draw_series(DashedLineSeries::new(
                    vec![(x0, *r), (x1, *r)],
                    2,
                    3,
                    RGBColor(128, 128, 128).stroke_width(2),
                ))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
                legend.push((
                    label.clone(),
                    RGBColor(128, 128, 128).stroke_width(2),
                    false,
                ));
            }
            for (k, (label, pts)) in f.series.iter().enumerate() {
                let color = COLORS[k % COLORS.len()];
                c.draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                legend.push((label.clone(), color.stroke_width(2), false));
            }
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
    for (k, (label, style, filled)) in legend.iter().enumerate() {
        let y = 60 + 24 * k as i32;
        let mark = if *filled {
            side.draw(&Rectangle::new([(8, y - 5), (32, y + 5)], *style))
        } else {
            side.draw(&PathElement::new(vec![(8, y), (32, y)], *style))
        };
        mark.map_err(|e| anyhow::anyhow!("{e}"))?;
        side.draw(&Text::new(
            label.clone(),
            (40, y - 7),
            ("sans-serif", 14).into_font(),
        ))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    drop((main, side, root));
    Ok(path)
}

/// A linear axis' tick label with `d` decimals. A tick at zero computed as −1e-17 would
/// read "-0.0"; rounding first and adding `0.0` (which turns −0 into 0) prevents that.
fn tick(v: f64, d: usize) -> String {
    let p = 10f64.powi(d as i32);
    format!("{:.d$}", (v * p).round() / p + 0.0)
}

/// A log axis' tick label: plain with two significant digits in a readable range, else
/// in scientific notation.
fn log_label(v: f64) -> String {
    if (1e-3..1e4).contains(&v) {
        let d = (1.0 - v.log10().floor()).max(0.0) as usize;
        format!("{v:.d$}")
    } else {
        format!("{v:.0e}")
    }
}

/// Digits after the point for tick labels over a range of `span`: about two significant
/// digits of the tick step, none for steps of one or more.
fn decimals(span: f64) -> usize {
    if !(span.is_finite() && span > 0.0) {
        return 0;
    }
    let step = span / 8.0;
    (-(step.log10().floor())).clamp(0.0, 12.0) as usize
}

/// Draw all figures of the run in `dir` from its files (the resolved `scenario.toml` names
/// the kind); returns their paths.
pub fn plot_run(dir: &Path, relative_to: u32) -> anyhow::Result<Vec<PathBuf>> {
    let scenario = Scenario::load(&dir.join("scenario.toml"))?;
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
    let figures = match &scenario.task {
        TaskSpec::Constellation { .. } => {
            let r_ref = dyncoop_agent::kinds::satellites::reference_radius(&scenario);
            satellite_figures(&t, &summary, relative_to, r_ref)?
        }
        TaskSpec::NarrowPath(np) => narrow_path_figures(&t, &summary, np)?,
        TaskSpec::Quadrotors(q) => quadrotor_figures(&t, &summary, q)?,
    };
    figures.iter().map(|f| draw(f, dir)).collect()
}

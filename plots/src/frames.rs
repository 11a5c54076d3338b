//! Pictures of fused frames (PNG, plotters). The font is compiled in (DejaVu Sans, see
//! `assets/DejaVuSans.LICENSE`), so rendering needs nothing from the machine.

use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Context};
use plotters::prelude::*;

use cpml_world::Layout;
use fusion_core::labels::Class;
use fusion_core::server::Cycle;
use netem::proxy::Transport;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn class_colour(c: Class) -> RGBColor {
    match c {
        Class::Unknown => RGBColor(150, 150, 150),
        Class::Workstation => RGBColor(31, 119, 180),
        Class::Robot => RGBColor(214, 39, 40),
        Class::Boundary => RGBColor(44, 160, 44),
        Class::Klt => RGBColor(255, 127, 14),
    }
}

/// Registers the embedded font once (plotters draws text with it).
pub(crate) fn ensure_font() -> anyhow::Result<()> {
    let mut font_error = None;
    REGISTER.call_once(|| {
        if plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_err() {
            font_error = Some(anyhow!("the embedded font did not load"));
        }
    });
    font_error.map_or(Ok(()), Err)
}

/// Draws `cycle` on `layout`: the fused points coloured by label (circle = first robot,
/// triangle = second), and the current frame's voxel graph (nodes coloured by label, each
/// node joined to its three nearest neighbours of the complete graph).
pub fn fused_frame_png(path: &Path, layout: &Layout, cycle: &Cycle) -> anyhow::Result<()> {
    ensure_font()?;
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::new(path, (1200, 1180)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(590);
        let a = &layout.arena;
        let (xr, yr) = ((a.x_min_m - 0.5)..(a.x_max_m + 0.5), (a.y_min_m - 0.5)..(a.y_max_m + 0.5));
        let robots: Vec<u32> = cycle.sources.iter().map(|s| s.robot_id).collect();
        let title = format!(
            "fusion cycle {}: {} points from robot(s) {:?} after filters and labels",
            cycle.index,
            cycle.points.len(),
            robots
        );
        let g = &cycle.graph;
        let n = g.current_nodes;
        let graph_title = format!(
            "voxel graph (0.1 m): {n} nodes, {} directed edges (3 nearest per node drawn)",
            n * n.saturating_sub(1)
        );
        for (area, caption, graph) in [(&top, title, false), (&bottom, graph_title, true)] {
            let mut chart = ChartBuilder::on(area)
                .caption(caption, ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(32)
                .y_label_area_size(40)
                .build_cartesian_2d(xr.clone(), yr.clone())?;
            chart.configure_mesh().x_desc("x [m]").y_desc("y [m]").light_line_style(WHITE.mix(0.0)).draw()?;
            chart.draw_series(std::iter::once(Rectangle::new(
                [(a.x_min_m, a.y_min_m), (a.x_max_m, a.y_max_m)],
                BLACK.stroke_width(2),
            )))?;
            for w in layout.workstations.iter().chain(&layout.klt_stacks) {
                let corners: Vec<(f64, f64)> = w.corners().iter().map(|p| (p.x, p.y)).collect();
                chart.draw_series(std::iter::once(Polygon::new(corners, RGBColor(220, 220, 220).filled())))?;
            }
            if !graph {
                for class in Class::ALL {
                    let colour = class_colour(class);
                    let pts: Vec<_> =
                        cycle.points.iter().zip(&cycle.labels).filter(|(_, c)| **c == class).map(|(p, _)| p).collect();
                    let first = robots.first().copied();
                    chart
                        .draw_series(
                            pts.iter().filter(|p| Some(p.robot_id) == first).map(|p| {
                                Circle::new((f64::from(p.global.x), f64::from(p.global.y)), 3, colour.filled())
                            }),
                        )?
                        .label(class.name())
                        .legend(move |(x, y)| Circle::new((x, y), 5, colour.filled()));
                    chart.draw_series(pts.iter().filter(|p| Some(p.robot_id) != first).map(|p| {
                        TriangleMarker::new((f64::from(p.global.x), f64::from(p.global.y)), 4, colour.filled())
                    }))?;
                }
                chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
            } else {
                let centre = |i: usize| {
                    let v = g.voxel[i];
                    ((f64::from(v[0]) + 0.5) * 0.1, (f64::from(v[1]) + 0.5) * 0.1)
                };
                let mut edges = Vec::new();
                for i in 0..n {
                    let (xi, yi) = centre(i);
                    let mut d: Vec<(f64, usize)> = (0..n)
                        .filter(|j| *j != i)
                        .map(|j| ((centre(j).0 - xi).powi(2) + (centre(j).1 - yi).powi(2), j))
                        .collect();
                    d.sort_by(|a, b| a.0.total_cmp(&b.0));
                    edges.extend(d.iter().take(3).map(|(_, j)| (centre(i), centre(*j))));
                }
                chart.draw_series(
                    edges.into_iter().map(|(p, q)| PathElement::new(vec![p, q], RGBColor(120, 120, 120).mix(0.5))),
                )?;
                chart.draw_series((0..n).map(|i| {
                    let (x, y) = centre(i);
                    let class = Class::ALL[usize::from(g.class[i]).min(4)];
                    let colour = if g.y[i] == 1 { class_colour(class) } else { class_colour(Class::Unknown) };
                    Rectangle::new([(x - 0.05, y - 0.05), (x + 0.05, y + 0.05)], colour.filled())
                }))?;
            }
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow!("{e}")).with_context(|| format!("drawing {}", path.display()))
}

pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

type PlotResult = Result<(), Box<dyn std::error::Error>>;
type Panel<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// One PNG with a panel per transport, side by side; `draw` fills each panel.
fn transport_panels(
    path: &Path,
    transports: &[Transport],
    mut draw: impl FnMut(&Panel<'_>, Transport) -> PlotResult,
) -> anyhow::Result<String> {
    let mut result = || -> PlotResult {
        let root = BitMapBackend::new(path, (760 * transports.len().max(1) as u32, 560)).into_drawing_area();
        root.fill(&WHITE)?;
        for (area, t) in root.split_evenly((1, transports.len().max(1))).iter().zip(transports) {
            draw(area, *t)?;
        }
        root.present()?;
        Ok(())
    };
    result().map_err(|e| anyhow!("{e}")).with_context(|| format!("drawing {}", path.display()))?;
    Ok(path.display().to_string())
}

/// The sweep's figures, one panel per transport: the uplink latency distribution (as a
/// complementary CDF, so tails show), end-to-end latency percentiles against the budgets, and
/// deadline-miss ratios. Returns the files written.
pub fn sweep_plots(dir: &Path, report: &crate::sweep::SweepReport) -> anyhow::Result<Vec<String>> {
    ensure_font()?;
    let mut transports: Vec<Transport> = report.points.iter().map(|p| p.condition.transport).collect();
    transports.sort();
    transports.dedup();
    let mut labels: Vec<String> = Vec::new();
    for p in &report.points {
        if !labels.contains(&p.condition.label()) {
            labels.push(p.condition.label());
        }
    }
    let x_of = |p: &crate::sweep::PointResult| labels.iter().position(|l| *l == p.condition.label());
    let on = |t: Transport| report.points.iter().filter(move |p| p.condition.transport == t);
    let x_range = -0.5f64..labels.len() as f64 - 0.5;
    let label_of = |x: &f64| labels.get(x.round().max(0.0) as usize).cloned().unwrap_or_default();
    let mut written = Vec::new();

    // 1. uplink latency CCDF
    let max_ms = report.points.iter().flat_map(|p| p.uplink_cdf_ms.last()).fold(1.0f64, |a, b| a.max(*b));
    written.push(transport_panels(&dir.join("uplink-latency-ccdf.png"), &transports, |area, t| {
        let mut chart = ChartBuilder::on(area)
            .caption(format!("uplink latency, radar frames over {t}: P(latency > x)"), ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d((0.01f64..max_ms * 1.5).log_scale(), (1e-3f64..1.0).log_scale())?;
        chart.configure_mesh().x_desc("one-way latency [ms]").y_desc("complementary CDF").draw()?;
        for p in on(t) {
            let v = &p.uplink_cdf_ms;
            let n = v.len() as f64;
            let c = PALETTE[x_of(p).unwrap_or(0) % PALETTE.len()];
            let pts: Vec<(f64, f64)> =
                v.iter().enumerate().map(|(i, x)| (x.max(0.01), (1.0 - i as f64 / n).max(1e-3))).collect();
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                .label(p.condition.label())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        Ok(())
    })?);

    // 2. end-to-end percentiles by condition, with the budgets as horizontal lines
    let top = report
        .points
        .iter()
        .filter_map(|p| p.live.end_to_end.max)
        .chain(report.budgets_ms.iter().copied())
        .fold(1.0f64, f64::max);
    written.push(transport_panels(&dir.join("end-to-end-latency.png"), &transports, |area, t| {
        let mut chart = ChartBuilder::on(area)
            .caption(format!("end-to-end latency per fused frame over {t}"), ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(x_range.clone(), (0.05f64..top * 2.0).log_scale())?;
        chart
            .configure_mesh()
            .x_labels(labels.len())
            .x_label_formatter(&label_of)
            .x_label_style(("sans-serif", 12))
            .y_desc("sensor time → fused output [ms]")
            .draw()?;
        for b in &report.budgets_ms {
            chart.draw_series(LineSeries::new(
                [(x_range.start, *b), (x_range.end, *b)],
                RGBColor(200, 0, 0).mix(0.4).stroke_width(1),
            ))?;
        }
        type Quantile = fn(&crate::sweep_metrics::LatencyMs) -> Option<f64>;
        let series: [(&str, Quantile, RGBColor); 3] =
            [("p50", |l| l.p50, PALETTE[0]), ("p99", |l| l.p99, PALETTE[1]), ("max", |l| l.max, PALETTE[3])];
        for (name, get, c) in series {
            let pts: Vec<(f64, f64)> =
                on(t).filter_map(|p| Some((x_of(p)? as f64, get(&p.live.end_to_end)?.max(0.05)))).collect();
            chart
                .draw_series(pts.iter().map(|p| Circle::new(*p, 5, c.filled())))?
                .label(name)
                .legend(move |(x, y)| Circle::new((x + 9, y), 5, c.filled()));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        Ok(())
    })?);

    // 3. deadline-miss ratio per budget (0 is drawn at the floor)
    const FLOOR: f64 = 1e-4;
    written.push(transport_panels(&dir.join("deadline-miss.png"), &transports, |area, t| {
        let mut chart = ChartBuilder::on(area)
            .caption(format!("deadline-miss ratio over {t} (0 drawn at 1e-4)"), ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(x_range.clone(), (FLOOR * 0.8..1.2f64).log_scale())?;
        chart
            .configure_mesh()
            .x_labels(labels.len())
            .x_label_formatter(&label_of)
            .x_label_style(("sans-serif", 12))
            .y_desc("frames not fused within the budget")
            .draw()?;
        for (k, b) in report.budgets_ms.iter().enumerate() {
            let c = PALETTE[k % PALETTE.len()];
            let key = format!("{b}ms");
            let shift = (k as f64 - (report.budgets_ms.len() as f64 - 1.0) / 2.0) * 0.12;
            let pts: Vec<(f64, f64)> = on(t)
                .filter_map(|p| Some((x_of(p)? as f64 + shift, p.live.deadline_miss.get(&key)?.max(FLOOR))))
                .collect();
            chart
                .draw_series(pts.iter().map(|p| Rectangle::new([(p.0 - 0.05, FLOOR * 0.8), *p], c.filled())))?
                .label(format!("budget {b} ms"))
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        Ok(())
    })?);
    Ok(written)
}

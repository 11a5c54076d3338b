//! The sweep's figures, drawn from its report (live, or read back from `sweep.json`).

use std::path::Path;

use plotters::prelude::*;

use cpml_system::sweep::metrics::{LatencyMs, RobotDownlink};
use cpml_system::sweep::report::{PointResult, SweepReport};
use netem::proxy::Transport;

use crate::draw::{draw_png, Panel, PlotError, PlotResult, PALETTE};

/// One PNG with a panel per transport, side by side; `draw` fills each panel.
fn transport_panels(
    path: &Path,
    transports: &[Transport],
    mut draw: impl FnMut(&Panel<'_>, Transport) -> PlotResult,
) -> Result<String, PlotError> {
    draw_png(path, (760 * transports.len().max(1) as u32, 560), |root| {
        for (area, t) in root.split_evenly((1, transports.len().max(1))).iter().zip(transports) {
            draw(area, *t)?;
        }
        Ok(())
    })
}

/// The sweep's figures, one panel per transport: the uplink latency distribution (as a
/// complementary CDF, so tails show), end-to-end latency percentiles against the budgets, and
/// deadline-miss ratios. Returns the files written.
pub fn sweep_plots(dir: &Path, report: &SweepReport) -> Result<Vec<String>, PlotError> {
    let mut transports: Vec<Transport> = report.points.iter().map(|p| p.condition.transport).collect();
    transports.sort();
    transports.dedup();
    let mut labels: Vec<String> = Vec::new();
    for p in &report.points {
        if !labels.contains(&p.condition.label()) {
            labels.push(p.condition.label());
        }
    }
    let x_of = |p: &PointResult| labels.iter().position(|l| *l == p.condition.label());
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
        type Quantile = fn(&LatencyMs) -> Option<f64>;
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
            let shift = (k as f64 - (report.budgets_ms.len() as f64 - 1.0) / 2.0) * 0.12;
            let pts: Vec<(f64, f64)> =
                on(t).filter_map(|p| Some((x_of(p)? as f64 + shift, p.deadline_miss(*b).max(FLOOR)))).collect();
            chart
                .draw_series(pts.iter().map(|p| Rectangle::new([(p.0 - 0.05, FLOOR * 0.8), *p], c.filled())))?
                .label(format!("budget {b} ms"))
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        Ok(())
    })?);

    // 4. perception: the server's F1 and what the robots hold at their present
    type Figure = fn(&PointResult) -> Option<f64>;
    let figures: [(&str, Figure, RGBColor); 3] = [
        ("occupancy F1 (server)", |p| p.occupancy_f1, PALETTE[0]),
        ("held precision now (robot mean)", |p| held(p, |d| d.held_precision_now), PALETTE[1]),
        ("held robots now (robot mean)", |p| held(p, |d| d.held_robot_precision_now), PALETTE[3]),
    ];
    let lowest =
        report.points.iter().flat_map(|p| figures.iter().filter_map(|(_, get, _)| get(p))).fold(1.0f64, f64::min);
    if lowest < 1.0 {
        let bottom = (lowest - 0.05).max(0.0);
        written.push(transport_panels(&dir.join("perception.png"), &transports, |area, t| {
            let mut chart = ChartBuilder::on(area)
                .caption(format!("what the link costs perception, over {t}"), ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(56)
                .build_cartesian_2d(x_range.clone(), bottom..1.0f64)?;
            chart
                .configure_mesh()
                .x_labels(labels.len())
                .x_label_formatter(&label_of)
                .x_label_style(("sans-serif", 12))
                .y_desc("share")
                .draw()?;
            for (name, get, c) in figures {
                let pts: Vec<(f64, f64)> = on(t).filter_map(|p| Some((x_of(p)? as f64, get(p)?))).collect();
                chart
                    .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?
                    .label(name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
                chart.draw_series(pts.iter().map(|p| Circle::new(*p, 4, c.filled())))?;
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
            Ok(())
        })?);
    }
    Ok(written)
}

/// The mean over the robots of a figure of what each held (None: no robot has it).
fn held(p: &PointResult, get: fn(&RobotDownlink) -> Option<f64>) -> Option<f64> {
    let v: Vec<f64> = p.live.per_robot.values().filter_map(|r| r.downlink.as_ref().and_then(get)).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

//! Figures of training runs (loss curves, validation confusion matrix, precision–recall) and
//! of evaluations (F1 per model with seed spread, baselines as lines).

use std::path::Path;

use plotters::prelude::*;
use trainer::fit::TrainReport;

use trainer::report::Row;

use crate::draw::{draw_png, PlotError, PALETTE};

/// loss.png, confusion.png and pr.png of a run; returns the files written.
pub fn training_plots(dir: &Path, report: &TrainReport) -> Result<Vec<String>, PlotError> {
    let mut written = Vec::new();
    let title = format!("{}, seed {}", report.config.spec, report.config.seed);
    let h = &report.history;
    let top = h.iter().flat_map(|e| [e.train_loss, e.val_loss]).filter(|v| v.is_finite()).fold(0.1f64, f64::max);
    written.push(draw_png(&dir.join("loss.png"), (900, 560), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("loss per epoch — {title}"), ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(0.5f64..h.len().max(1) as f64 + 0.5, 0f64..top * 1.1)?;
        chart.configure_mesh().x_desc("epoch").y_desc("BCE (pos_weight)").draw()?;
        for (name, c, get) in [
            ("train", PALETTE[0], (|e: &trainer::fit::EpochRecord| e.train_loss) as fn(&_) -> f64),
            ("validation", PALETTE[1], |e| e.val_loss),
        ] {
            chart
                .draw_series(LineSeries::new(h.iter().map(|e| (e.epoch as f64, get(e))), c.stroke_width(2)))?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        }
        chart.draw_series(std::iter::once(Circle::new(
            (report.best_epoch as f64, report.best_val_loss),
            6,
            PALETTE[1].filled(),
        )))?;
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        Ok(())
    })?);
    let c = report.validation.confusion;
    written.push(draw_png(&dir.join("confusion.png"), (560, 520), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("validation confusion — {title}"), ("sans-serif", 16))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(90)
            .build_cartesian_2d(0f64..2.0, 0f64..2.0)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(0)
            .y_labels(0)
            .x_desc("predicted: unoccupied (left) · occupied (right)")
            .y_desc("true: unoccupied (bottom) · occupied (top)")
            .draw()?;
        let total = (c.tn + c.fp + c.fn_ + c.tp).max(1) as f64;
        for (x, y, n, name) in [(0, 0, c.tn, "TN"), (1, 0, c.fp, "FP"), (0, 1, c.fn_, "FN"), (1, 1, c.tp, "TP")] {
            let share = n as f64 / total;
            let (x, y) = (f64::from(x), f64::from(y));
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x, y), (x + 1.0, y + 1.0)],
                PALETTE[0].mix(0.15 + 0.85 * share).filled(),
            )))?;
            chart.draw_series(std::iter::once(Text::new(name, (x + 0.42, y + 0.7), ("sans-serif", 22))))?;
            chart.draw_series(std::iter::once(Text::new(
                format!("{n} ({:.1} %)", 100.0 * share),
                (x + 0.22, y + 0.5),
                ("sans-serif", 18),
            )))?;
        }
        Ok(())
    })?);
    written.push(draw_png(&dir.join("pr.png"), (640, 560), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("validation precision–recall — {title}"), ("sans-serif", 16))
            .margin(14)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..1.0, 0f64..1.0)?;
        chart.configure_mesh().x_desc("recall").y_desc("precision").draw()?;
        let pts: Vec<(f64, f64)> = report.pr_curve.iter().map(|(_, p, r)| (*r, *p)).collect();
        chart.draw_series(LineSeries::new(pts.clone(), PALETTE[0].stroke_width(2)))?;
        chart.draw_series(pts.iter().map(|p| Circle::new(*p, 3, PALETTE[0].filled())))?;
        let v = &report.validation;
        chart.draw_series(std::iter::once(Circle::new((v.recall, v.precision), 7, PALETTE[1].filled())))?;
        Ok(())
    })?);
    Ok(written)
}

/// A short label for a row name ("standard-gatv2 residual T1 knn:16 +offsets" → "Std+res k16+off",
/// "radius:0.6:32" → "r0.6:32").
fn short_name(name: &str, window: usize) -> String {
    name.replace(&format!(" T{window}"), "")
        .replace("standard-gatv2", "Std")
        .replace("complex-gatv2", "Cx")
        .replace("ecc", "ECC")
        .replace("voxel-mlp", "MLP")
        .replace(" residual", "+res")
        .replace(" single-robot", " 1-robot")
        .replace(" knn:", " k")
        .replace(" radius:", " r")
        .replace(" +offsets", "+off")
        .replace(" shards", "sh")
}

/// eval-f1.png: test F1 of every trained model (mean, ± sd over seeds as whiskers, the value
/// on top), one panel per window; the best untrained baseline dashed, the voxel MLP dotted.
pub fn eval_plot(path: &Path, rows: &[Row]) -> Result<String, PlotError> {
    let mut windows: Vec<usize> = rows.iter().map(|r| r.window).collect();
    windows.dedup();
    let lowest = rows.iter().map(|r| r.f1.0).fold(1.0f64, f64::min);
    let bottom = ((lowest - 0.05) * 20.0).floor().max(0.0) / 20.0;
    // a panel widens with its bars, so their labels never overlap
    let most = windows.iter().map(|w| rows.iter().filter(|r| r.window == *w && r.seeds > 0).count()).max();
    let panel = (140 * most.unwrap_or(0) as u32).max(760);
    draw_png(path, (panel * windows.len().max(1) as u32, 560), |root| {
        for (area, w) in root.split_evenly((1, windows.len().max(1))).iter().zip(&windows) {
            let models: Vec<&Row> = rows.iter().filter(|r| r.window == *w && r.seeds > 0).collect();
            let baseline =
                rows.iter().filter(|r| r.window == *w && r.seeds == 0).map(|r| r.f1.0).fold(0.0f64, f64::max);
            let mlp = models.iter().find(|r| r.name.starts_with("voxel-mlp")).map(|r| r.f1.0);
            let mut chart = ChartBuilder::on(area)
                .caption(format!("test F1, T{w} (simulated data)"), ("sans-serif", 18))
                .margin(14)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .build_cartesian_2d(-0.5f64..models.len().max(1) as f64 - 0.5, bottom..1.0)?;
            let names: Vec<String> = models.iter().map(|r| short_name(&r.name, *w)).collect();
            chart
                .configure_mesh()
                .x_labels(models.len().max(1))
                .x_label_formatter(&|x| names.get(x.round().max(0.0) as usize).cloned().unwrap_or_default())
                .x_label_style(("sans-serif", 13))
                .y_desc("F1")
                .draw()?;
            for (i, r) in models.iter().enumerate() {
                let x = i as f64;
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(x - 0.3, bottom), (x + 0.3, r.f1.0)],
                    PALETTE[i % PALETTE.len()].mix(0.8).filled(),
                )))?;
                if r.seeds > 1 {
                    chart.draw_series(std::iter::once(PathElement::new(
                        vec![(x, r.f1.0 - r.f1.1), (x, r.f1.0 + r.f1.1)],
                        BLACK.stroke_width(2),
                    )))?;
                }
                chart.draw_series(std::iter::once(Text::new(
                    format!("{:.3}", r.f1.0),
                    (x - 0.2, r.f1.0 + 0.01),
                    ("sans-serif", 13),
                )))?;
            }
            let span = [(-0.5, 0.0), (models.len() as f64 - 0.5, 0.0)];
            let red = RGBColor(200, 0, 0);
            chart
                .draw_series(DashedLineSeries::new(span.map(|(x, _)| (x, baseline)), 8, 5, red.stroke_width(2)))?
                .label(format!("best untrained baseline {baseline:.3}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], red.stroke_width(2)));
            if let Some(m) = mlp {
                chart
                    .draw_series(DashedLineSeries::new(span.map(|(x, _)| (x, m)), 2, 4, BLACK.stroke_width(2)))?
                    .label(format!("voxel MLP {m:.3}"))
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(2)));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()?;
        }
        Ok(())
    })
}

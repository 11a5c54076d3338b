//! A fused frame (its points by label and its voxel graph) and a map's 2-D grid.

use std::path::Path;

use plotters::prelude::*;

use cpml_proto::v1::MapGrid;
use cpml_world::Layout;
use fusion_core::labels::Class;
use fusion_core::server::Cycle;

use crate::draw::{draw_png, PlotError};

fn class_colour(c: Class) -> RGBColor {
    match c {
        Class::Unknown => RGBColor(150, 150, 150),
        Class::Workstation => RGBColor(31, 119, 180),
        Class::Robot => RGBColor(214, 39, 40),
        Class::Boundary => RGBColor(44, 160, 44),
        Class::Klt => RGBColor(255, 127, 14),
    }
}

/// Draws `cycle` on `layout`: the fused points coloured by label (circle = first robot,
/// triangle = second), and the current frame's voxel graph (nodes coloured by label, each
/// node joined to its three nearest neighbours of the complete graph).
pub fn fused_frame_png(path: &Path, layout: &Layout, cycle: &Cycle) -> Result<String, PlotError> {
    draw_png(path, (1200, 1180), |root| {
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
        Ok(())
    })
}

/// Draws a grid: unknown cells light blue, known ones from white (free) to black (occupied).
pub fn grid_png(path: &Path, g: &MapGrid) -> Result<String, PlotError> {
    let (w, h) = (g.width.max(1), g.height.max(1));
    let scale = (900 / w.max(h)).clamp(1, 40);
    draw_png(path, (w * scale + 80, h * scale + 70), |root| {
        let r = f64::from(g.resolution_m);
        let (x0, y0) = (g.origin_x_m, g.origin_y_m);
        let mut chart = ChartBuilder::on(root)
            .caption(format!("occupancy grid, {} m cells", g.resolution_m), ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d(x0..x0 + f64::from(w) * r, y0..y0 + f64::from(h) * r)?;
        chart.configure_mesh().disable_mesh().x_desc("x (m)").y_desc("y (m)").draw()?;
        chart.draw_series(g.cells.iter().enumerate().map(|(i, c)| {
            let (col, row) = ((i % w as usize) as f64, (i / w as usize) as f64);
            let colour = match *c as i8 {
                -1 => RGBColor(220, 232, 245),
                p => {
                    let v = (255.0 * (1.0 - f64::from(p) / 100.0)) as u8;
                    RGBColor(v, v, v)
                }
            };
            Rectangle::new(
                [(x0 + col * r, y0 + row * r), (x0 + (col + 1.0) * r, y0 + (row + 1.0) * r)],
                colour.filled(),
            )
        }))?;
        Ok(())
    })
}

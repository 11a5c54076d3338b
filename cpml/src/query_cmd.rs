//! `cpml query`: asks a running server's occupancy map (`<prefix>/occupancy/map`) for the whole
//! map, a box, a point or a 2-D grid, and prints a table or JSON (the same JSON as
//! `examples/python/query_map.py`), optionally drawing the grid as a PNG.

use std::path::PathBuf;

use anyhow::Context;
use serde_json::{json, Value};

use cpml_proto::v1::{self, occupancy_map_reply::Answer};

use crate::client_args::{close, ClientArgs};

/// Arguments of `cpml query`: no region flag asks for the whole map.
#[derive(Debug, clap::Args)]
pub struct QueryArgs {
    /// Voxels overlapping this box: X0,Y0,Z0,X1,Y1,Z1 in metres, lower corner first (with
    /// --grid: the grid's region).
    #[arg(long = "box", value_name = "X0,Y0,Z0,X1,Y1,Z1", allow_hyphen_values = true)]
    corners: Option<String>,
    /// Is the point X,Y,Z (metres) occupied, with what probability, seen how long ago?
    #[arg(long, value_name = "X,Y,Z", allow_hyphen_values = true, conflicts_with_all = ["corners", "grid", "min_p", "page", "limit"])]
    point: Option<String>,
    /// A 2-D occupancy grid (highest probability per column) with cells of this side, metres.
    #[arg(long, value_name = "RES_M", conflicts_with_all = ["min_p", "page", "limit"])]
    grid: Option<String>,
    /// Voxel lists: voxels with probability at least this (default: the occupied ones, p > 0.5).
    #[arg(long)]
    min_p: Option<f64>,
    /// Voxel lists: the page to fetch, from 0.
    #[arg(long)]
    page: Option<u32>,
    /// Voxel lists: voxels per page (at most the server's `map.max_page_voxels`).
    #[arg(long)]
    limit: Option<u32>,
    /// With --grid: also draw the grid to this PNG file.
    #[arg(long, requires = "grid")]
    png: Option<PathBuf>,
    /// Output: a table or JSON.
    #[arg(long, value_enum, default_value_t = Format::Table)]
    format: Format,
    #[command(flatten)]
    client: ClientArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Format {
    Table,
    Json,
}

impl QueryArgs {
    /// The selector parameters (docs/map.md) this query sends.
    fn parameters(&self) -> String {
        let mut p = Vec::new();
        p.extend(self.point.as_ref().map(|v| format!("point={v}")));
        p.extend(self.grid.as_ref().map(|v| format!("grid={v}")));
        p.extend(self.corners.as_ref().map(|v| format!("box={v}")));
        p.extend(self.min_p.map(|v| format!("min_p={v}")));
        p.extend(self.page.map(|v| format!("page={v}")));
        p.extend(self.limit.map(|v| format!("limit={v}")));
        p.join(";")
    }
}

pub async fn run(args: QueryArgs) -> anyhow::Result<()> {
    let (keys, zenoh, timeout) = args.client.open().await?;
    let parameters = args.parameters();
    let reply = fusion_server::client::query_map(&zenoh, &keys, &parameters, timeout).await;
    close(zenoh).await?;
    let reply = reply.context("asking the occupancy map")?;
    let missing = occupancy_map::merge::missing_regions(&reply);
    if !missing.is_empty() {
        // a partial map is still an answer; the gap goes to stderr so scripts see it
        eprintln!(
            "warning: no server answered for region(s) {} of the hall within the timeout: the map is partial",
            missing.join(", ")
        );
    }
    if let (Some(path), Some(Answer::Grid(grid))) = (&args.png, &reply.answer) {
        cpml_plots::grid_png(path, grid)?;
        eprintln!("grid drawn to {}", path.display());
    }
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&reply_json(&reply))?),
        Format::Table => print_table(&reply),
    }
    Ok(())
}

/// The reply as JSON. `examples/python/query_map.py` writes the same document, field for field.
pub fn reply_json(r: &v1::OccupancyMapReply) -> Value {
    let mut doc = json!({
        "map_timestamp_ns": r.map_timestamp_ns,
        "newest_frame_ns": r.newest_frame_ns,
        "newest_frame_age_ns": r.newest_frame_age_ns,
        "voxel_size_m": r.voxel_size_m,
        "frames": r.frames,
        "map_voxels": r.map_voxels,
        "regions": r.regions,
        "missing_regions": occupancy_map::merge::missing_regions(r),
    });
    let (name, answer) = match &r.answer {
        Some(Answer::Voxels(v)) => (
            "voxels",
            json!({
                "total": v.total, "page": v.page, "pages": v.pages,
                "min_probability": v.min_probability, "occupied_only": v.occupied_only,
                "voxels": v.voxels.iter().map(|x| json!({
                    "ix": x.ix, "iy": x.iy, "iz": x.iz, "probability": x.probability,
                    "robot_ids": x.robot_ids, "observed_ns": x.observed_ns,
                })).collect::<Vec<_>>(),
            }),
        ),
        Some(Answer::Point(p)) => (
            "point",
            json!({
                "x_m": p.x_m, "y_m": p.y_m, "z_m": p.z_m, "ix": p.ix, "iy": p.iy, "iz": p.iz,
                "known": p.known, "occupied": p.occupied, "probability": p.probability,
                "robot_ids": p.robot_ids, "observed_ns": p.observed_ns, "age_ns": p.age_ns,
            }),
        ),
        Some(Answer::Grid(g)) => (
            "grid",
            json!({
                "origin_x_m": g.origin_x_m, "origin_y_m": g.origin_y_m, "resolution_m": g.resolution_m,
                "width": g.width, "height": g.height, "z_min_m": g.z_min_m, "z_max_m": g.z_max_m,
                "cells": g.cells.iter().map(|c| *c as i8).collect::<Vec<_>>(),
            }),
        ),
        None => ("none", Value::Null),
    };
    doc[name] = answer;
    doc
}

fn print_table(r: &v1::OccupancyMapReply) {
    println!(
        "map at {:.3} s ({} frames, {} voxels, voxel {} m); newest radar frame {:.1} ms old",
        r.map_timestamp_ns as f64 / 1e9,
        r.frames,
        r.map_voxels,
        r.voxel_size_m,
        r.newest_frame_age_ns as f64 / 1e6
    );
    if !r.regions.is_empty() {
        println!("answered by the servers of regions {}", r.regions.join(", "));
    }
    let centre = |i: i32| (f64::from(i) + 0.5) * f64::from(r.voxel_size_m);
    match &r.answer {
        Some(Answer::Voxels(v)) => {
            let filter = if v.occupied_only { "occupied".to_owned() } else { format!("p ≥ {}", v.min_probability) };
            println!("{} voxels ({filter}), page {} of {}:", v.total, v.page + 1, v.pages);
            println!(
                "{:>6} {:>6} {:>6} {:>8} {:>8} {:>8} {:>7} {:>10}  robots",
                "ix", "iy", "iz", "x m", "y m", "z m", "p", "seen ms"
            );
            for x in &v.voxels {
                println!(
                    "{:>6} {:>6} {:>6} {:>8.2} {:>8.2} {:>8.2} {:>7.3} {:>10.1}  {:?}",
                    x.ix,
                    x.iy,
                    x.iz,
                    centre(x.ix),
                    centre(x.iy),
                    centre(x.iz),
                    x.probability,
                    (r.header.as_ref().map_or(0, |h| h.source_timestamp_ns) - x.observed_ns) as f64 / 1e6,
                    x.robot_ids
                );
            }
        }
        Some(Answer::Point(p)) => {
            let verdict = match (p.known, p.occupied) {
                (false, _) => "unknown (never observed, or its evidence has decayed)",
                (true, true) => "occupied",
                (true, false) => "free",
            };
            println!("({}, {}, {}) m → voxel ({}, {}, {}): {verdict}", p.x_m, p.y_m, p.z_m, p.ix, p.iy, p.iz);
            println!("  probability {:.3}", p.probability);
            if p.known {
                println!("  seen {:.1} ms ago by robot(s) {:?}", p.age_ns as f64 / 1e6, p.robot_ids);
            }
        }
        Some(Answer::Grid(g)) => {
            println!(
                "{} × {} grid, {} m cells from ({}, {}) m, z {}..{} m ('#' p > 0.5, '.' known free, ' ' unknown):",
                g.width, g.height, g.resolution_m, g.origin_x_m, g.origin_y_m, g.z_min_m, g.z_max_m
            );
            for row in (0..g.height as usize).rev() {
                let line: String = g.cells[row * g.width as usize..(row + 1) * g.width as usize]
                    .iter()
                    .map(|c| match *c as i8 {
                        -1 => ' ',
                        p if p > 50 => '#',
                        _ => '.',
                    })
                    .collect();
                println!("|{line}|");
            }
        }
        None => println!("(empty reply)"),
    }
}

//! Arena and layouts: what stands where. Layouts are TOML files (format in `layouts/README.md`).

use nalgebra::{Point2, Vector2};
use serde::Deserialize;

use crate::geometry::{Prism, RayHit};

/// Workstation footprint [T]: 1.0 m × 0.65 m.
pub const WORKSTATION_LENGTH_M: f64 = 1.0;
/// Workstation footprint width [T].
pub const WORKSTATION_WIDTH_M: f64 = 0.65;
/// KLT box: 0.4 × 0.3 × 0.3 m.
pub const KLT_LENGTH_M: f64 = 0.4;
/// KLT box width.
pub const KLT_WIDTH_M: f64 = 0.3;
/// KLT box height; a stack of n boxes is n times this.
pub const KLT_HEIGHT_M: f64 = 0.3;

/// The walled, flat-floored arena.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arena {
    /// West wall, metres.
    pub x_min_m: f64,
    /// East wall.
    pub x_max_m: f64,
    /// South wall.
    pub y_min_m: f64,
    /// North wall.
    pub y_max_m: f64,
    /// Height of the walls.
    #[serde(default = "default_wall_height")]
    pub wall_height_m: f64,
    /// Height of the ceiling (a source of radar clutter).
    #[serde(default = "default_ceiling_height")]
    pub ceiling_height_m: f64,
}

fn default_wall_height() -> f64 {
    3.0
}
fn default_ceiling_height() -> f64 {
    3.5
}

impl Default for Arena {
    /// The thesis arena [T]: 20.7 m × 9.92 m, x ∈ [-11.1, 9.6], y ∈ [-4.42, 5.5].
    fn default() -> Self {
        Arena {
            x_min_m: -11.1,
            x_max_m: 9.6,
            y_min_m: -4.42,
            y_max_m: 5.5,
            wall_height_m: default_wall_height(),
            ceiling_height_m: default_ceiling_height(),
        }
    }
}

impl Arena {
    /// Whether `p` is inside the walls with at least `margin_m` to spare.
    pub fn contains(&self, p: Point2<f64>, margin_m: f64) -> bool {
        p.x >= self.x_min_m + margin_m
            && p.x <= self.x_max_m - margin_m
            && p.y >= self.y_min_m + margin_m
            && p.y <= self.y_max_m - margin_m
    }

    /// Distance from an inside point to the nearest wall.
    pub fn wall_distance(&self, p: Point2<f64>) -> f64 {
        (p.x - self.x_min_m).min(self.x_max_m - p.x).min(p.y - self.y_min_m).min(self.y_max_m - p.y)
    }

    /// Where a ray from inside the arena meets a wall: (wall index 0..4 = W, E, S, N, hit).
    pub fn ray_exit(&self, origin: Point2<f64>, dir: Vector2<f64>) -> Option<(u8, RayHit)> {
        let mut best: Option<(u8, RayHit)> = None;
        let candidates = [
            (0u8, dir.x < 0.0, (self.x_min_m - origin.x) / dir.x, Vector2::new(1.0, 0.0)),
            (1, dir.x > 0.0, (self.x_max_m - origin.x) / dir.x, Vector2::new(-1.0, 0.0)),
            (2, dir.y < 0.0, (self.y_min_m - origin.y) / dir.y, Vector2::new(0.0, 1.0)),
            (3, dir.y > 0.0, (self.y_max_m - origin.y) / dir.y, Vector2::new(0.0, -1.0)),
        ];
        for (wall, facing, t, normal) in candidates {
            if facing && t >= 0.0 && best.is_none_or(|(_, b)| t < b.range_m) {
                best = Some((wall, RayHit { range_m: t, normal }));
            }
        }
        best
    }

    /// Each wall as a line: (index, a point on it, inward unit normal).
    pub fn walls(&self) -> [(u8, Point2<f64>, Vector2<f64>); 4] {
        [
            (0, Point2::new(self.x_min_m, 0.0), Vector2::new(1.0, 0.0)),
            (1, Point2::new(self.x_max_m, 0.0), Vector2::new(-1.0, 0.0)),
            (2, Point2::new(0.0, self.y_min_m), Vector2::new(0.0, 1.0)),
            (3, Point2::new(0.0, self.y_max_m), Vector2::new(0.0, -1.0)),
        ]
    }
}

/// A placed workstation or KLT stack as it appears in the layout file.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Placement {
    /// Footprint centre x, metres.
    pub x_m: f64,
    /// Footprint centre y, metres.
    pub y_m: f64,
    /// Rotation of the long side from the x axis, degrees.
    #[serde(default)]
    pub yaw_deg: f64,
    /// Workstations: top height (default 0.9 m). KLT stacks: number of boxes (default 1).
    #[serde(default)]
    pub height_m: Option<f64>,
    /// KLT stacks only: boxes in the stack.
    #[serde(default)]
    pub boxes: Option<u32>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LayoutFile {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default)]
    arena: Option<Arena>,
    #[serde(default, rename = "workstation")]
    workstations: Vec<Placement>,
    #[serde(default, rename = "klt")]
    klt_stacks: Vec<Placement>,
}

/// Why a layout could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    /// The file could not be read.
    #[error("reading layout {path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// Not valid TOML or a field of the wrong type.
    #[error("parsing layout {origin}: {message}")]
    Parse {
        /// File path or built-in name.
        origin: String,
        /// The TOML parser's message (names the field and line).
        message: String,
    },
    /// Parsed, but geometrically invalid.
    #[error("layout {origin}: field `{field}`: {reason}")]
    Invalid {
        /// File path or built-in name.
        origin: String,
        /// The offending field, e.g. `workstation[2].x_m`.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// Neither a built-in layout nor a readable file.
    #[error("unknown layout {0:?}: use layout1, layout2, layout3, generated:SEED or a path to a .toml file")]
    Unknown(String),
}

/// Default workstation height (our choice; the thesis gives only the footprint).
pub const WORKSTATION_HEIGHT_M: f64 = 0.9;

/// A static object of the world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StaticObject {
    /// Arena wall 0..4 (west, east, south, north).
    Wall(u8),
    /// Workstation by index in the layout.
    Workstation(u16),
    /// KLT stack by index in the layout.
    Klt(u16),
}

/// An arena with its workstations and KLT stacks.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Short name (`layout1`).
    pub name: String,
    /// Free text.
    pub description: String,
    /// The walls.
    pub arena: Arena,
    /// Workstation boxes, in file order.
    pub workstations: Vec<Prism>,
    /// KLT stacks, in file order.
    pub klt_stacks: Vec<Prism>,
}

const BUILTIN: [(&str, &str); 3] = [
    ("layout1", include_str!("../../layouts/layout1.toml")),
    ("layout2", include_str!("../../layouts/layout2.toml")),
    ("layout3", include_str!("../../layouts/layout3.toml")),
];

impl Layout {
    /// Names of the layouts shipped with CPML.
    pub fn builtin_names() -> impl Iterator<Item = &'static str> {
        BUILTIN.iter().map(|(n, _)| *n)
    }

    /// A shipped layout by name, a generated one (`generated:SEED`), or a layout file by path.
    pub fn load(name_or_path: &str) -> Result<Layout, LayoutError> {
        let (text, origin) = Layout::source(name_or_path)?;
        Layout::from_toml(&text, &origin)
    }

    /// The layout TOML behind [`Layout::load`]'s name, checked: a shipped layout's file, a
    /// generated layout's text (to save and edit), or the file itself.
    pub fn toml(name_or_path: &str) -> Result<String, LayoutError> {
        let (text, origin) = Layout::source(name_or_path)?;
        Layout::from_toml(&text, &origin)?;
        Ok(text)
    }

    /// A layout's text and the name its errors give.
    fn source(name_or_path: &str) -> Result<(String, String), LayoutError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Ok(((*text).to_owned(), (*name).to_owned()));
        }
        if let Some(seed) = crate::generate::generated_seed(name_or_path) {
            let seed = seed.map_err(|e| LayoutError::Invalid {
                origin: name_or_path.to_owned(),
                field: "seed".into(),
                reason: format!("{e}: a generated layout is generated:SEED with SEED a whole number ≥ 0"),
            })?;
            return Ok((crate::generate::generated_toml(seed), name_or_path.to_owned()));
        }
        let path = std::path::Path::new(name_or_path);
        if !path.exists() {
            return Err(LayoutError::Unknown(name_or_path.to_owned()));
        }
        let text = std::fs::read_to_string(path)
            .map_err(|source| LayoutError::Io { path: name_or_path.to_owned(), source })?;
        Ok((text, name_or_path.to_owned()))
    }

    /// Parses and validates layout TOML; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Layout, LayoutError> {
        let file: LayoutFile = toml::from_str(text)
            .map_err(|e| LayoutError::Parse { origin: origin.to_owned(), message: e.to_string() })?;
        let invalid = |field: String, reason: String| LayoutError::Invalid { origin: origin.to_owned(), field, reason };
        let arena = file.arena.unwrap_or_default();
        if !(arena.x_max_m - arena.x_min_m >= 2.0 && arena.y_max_m - arena.y_min_m >= 2.0) {
            return Err(invalid("arena".into(), "must be at least 2 m × 2 m with min < max".into()));
        }
        if !(arena.wall_height_m > 0.0 && arena.ceiling_height_m >= arena.wall_height_m) {
            return Err(invalid("arena.ceiling_height_m".into(), "must be ≥ wall_height_m > 0".into()));
        }
        let place = |kind: &str, i: usize, p: &Placement, length: f64, width: f64, height: f64| {
            let field = |f: &str| format!("{kind}[{i}].{f}");
            for (f, v) in [("x_m", p.x_m), ("y_m", p.y_m), ("yaw_deg", p.yaw_deg), ("height_m", height)] {
                if !v.is_finite() {
                    return Err(invalid(field(f), "must be a finite number".into()));
                }
            }
            if height <= 0.0 {
                return Err(invalid(field("height_m"), "must be positive".into()));
            }
            let prism = Prism::new(Point2::new(p.x_m, p.y_m), length, width, p.yaw_deg.to_radians(), height);
            let inside = prism.faces().iter().all(|(a, _, _)| arena.contains(*a, 0.0));
            if !inside {
                return Err(invalid(field("x_m"), "the footprint reaches outside the arena".into()));
            }
            Ok(prism)
        };
        let workstations = file
            .workstations
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if p.boxes.is_some() {
                    return Err(invalid(format!("workstation[{i}].boxes"), "only KLT stacks have boxes".into()));
                }
                let h = p.height_m.unwrap_or(WORKSTATION_HEIGHT_M);
                place("workstation", i, p, WORKSTATION_LENGTH_M, WORKSTATION_WIDTH_M, h)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let klt_stacks = file
            .klt_stacks
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if p.height_m.is_some() {
                    return Err(invalid(format!("klt[{i}].height_m"), "a KLT stack's height is boxes × 0.3 m".into()));
                }
                let boxes = p.boxes.unwrap_or(1);
                if boxes == 0 || boxes > 8 {
                    return Err(invalid(format!("klt[{i}].boxes"), "must be 1..=8".into()));
                }
                place("klt", i, p, KLT_LENGTH_M, KLT_WIDTH_M, f64::from(boxes) * KLT_HEIGHT_M)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Layout { name: file.name, description: file.description, arena, workstations, klt_stacks })
    }

    /// Every static prism with its id (workstations then KLT stacks).
    pub fn obstacles(&self) -> impl Iterator<Item = (StaticObject, &Prism)> {
        let ws = self.workstations.iter().enumerate().map(|(i, p)| (StaticObject::Workstation(i as u16), p));
        let klt = self.klt_stacks.iter().enumerate().map(|(i, p)| (StaticObject::Klt(i as u16), p));
        ws.chain(klt)
    }

    /// Smallest distance from `p` to any obstacle footprint or wall.
    pub fn clearance(&self, p: Point2<f64>) -> f64 {
        self.obstacles().map(|(_, o)| o.distance(p)).fold(self.arena.wall_distance(p), f64::min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_layouts_load_with_five_workstations() {
        for name in Layout::builtin_names() {
            let l = Layout::load(name).unwrap();
            assert_eq!(l.workstations.len(), 5, "{name}");
            assert_eq!(l.arena, Arena::default());
        }
    }

    #[test]
    fn errors_name_the_field() {
        let e = Layout::from_toml("name='x'\n[[workstation]]\nx_m=50.0\ny_m=0.0\n", "t").unwrap_err();
        assert!(e.to_string().contains("workstation[0].x_m"), "{e}");
        let e = Layout::from_toml("name='x'\n[[klt]]\nx_m=0.0\ny_m=0.0\nboxes=0\n", "t").unwrap_err();
        assert!(e.to_string().contains("klt[0].boxes"), "{e}");
        let e = Layout::from_toml("name='x'\n[[workstation]]\nx_m=0.0\ny_m=0.0\ncolour=1\n", "t").unwrap_err();
        assert!(e.to_string().contains("colour"), "{e}");
        assert!(matches!(Layout::load("no-such-layout"), Err(LayoutError::Unknown(_))));
    }

    #[test]
    fn ray_from_the_centre_meets_the_east_wall() {
        let a = Arena::default();
        let (wall, hit) = a.ray_exit(Point2::new(0.0, 0.0), Vector2::new(1.0, 0.0)).unwrap();
        assert_eq!(wall, 1);
        assert!((hit.range_m - 9.6).abs() < 1e-12);
    }
}

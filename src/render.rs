//! Pictures for `chiro demo`: a top-down plan of the semantic mesh per story with the room
//! graph drawn over it, and the estimated trajectory against the truth.
//!
//! Plain software rasterization into an [`image::RgbImage`] (orthographic, north up); text is a
//! built-in 3×5 pixel font, so no font files or plotting libraries are needed.

use chiro_hsg::{Attributes, EdgeKind, LayerId, RoomKind, SceneGraph};
use image::{Rgb, RgbImage};
use nalgebra::Vector3;

const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const INK: Rgb<u8> = Rgb([20, 20, 20]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
/// Glyph scale of the built-in font (a 3×5 glyph becomes 6×10 pixels).
const TEXT_SCALE: i64 = 2;
/// Room colors by kind.
const ROOM_COLOR: Rgb<u8> = Rgb([30, 60, 200]);
const CORRIDOR_COLOR: Rgb<u8> = Rgb([0, 140, 60]);
const STAIRS_COLOR: Rgb<u8> = Rgb([190, 0, 170]);

/// A triangle mesh with one color per vertex (what [`chiro_tsdf::BlockMesh`] holds).
#[derive(Debug, Clone, Copy)]
pub struct MeshRef<'a> {
    /// Vertex positions, m (world frame, z up).
    pub positions: &'a [[f32; 3]],
    /// One color per vertex.
    pub colors: &'a [[u8; 3]],
    /// Triangles as vertex indices.
    pub triangles: &'a [[u32; 3]],
}

/// An image canvas with a z-buffer and simple drawing primitives.
struct Canvas {
    img: RgbImage,
    depth: Vec<f32>,
}

impl Canvas {
    fn new(width: u32, height: u32) -> Self {
        Canvas {
            img: RgbImage::from_pixel(width.max(1), height.max(1), BACKGROUND),
            depth: vec![f32::NEG_INFINITY; (width.max(1) as usize) * (height.max(1) as usize)],
        }
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u64) < u64::from(self.img.width()) && (y as u64) < u64::from(self.img.height()) {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    /// Writes `c` where `z` is above what the pixel holds.
    fn put_z(&mut self, x: i64, y: i64, z: f32, c: Rgb<u8>) {
        let (w, h) = (i64::from(self.img.width()), i64::from(self.img.height()));
        if x < 0 || y < 0 || x >= w || y >= h {
            return;
        }
        let i = (y * w + x) as usize;
        if let Some(d) = self.depth.get_mut(i)
            && z > *d
        {
            *d = z;
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    /// Fills the triangle (pixel coordinates) with a constant color and height.
    fn triangle(&mut self, p: [(f64, f64); 3], z: f32, c: Rgb<u8>) {
        let edge = |a: (f64, f64), b: (f64, f64), x: f64, y: f64| (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0);
        let area = edge(p[0], p[1], p[2].0, p[2].1);
        if area.abs() < 1e-12 {
            return;
        }
        let (w, h) = (f64::from(self.img.width()), f64::from(self.img.height()));
        let x0 = p.iter().map(|q| q.0).fold(f64::INFINITY, f64::min).floor().max(0.0);
        let x1 = p.iter().map(|q| q.0).fold(f64::NEG_INFINITY, f64::max).ceil().min(w - 1.0);
        let y0 = p.iter().map(|q| q.1).fold(f64::INFINITY, f64::min).floor().max(0.0);
        let y1 = p.iter().map(|q| q.1).fold(f64::NEG_INFINITY, f64::max).ceil().min(h - 1.0);
        if x0 > x1 || y0 > y1 {
            return;
        }
        for yi in (y0 as i64)..=(y1 as i64) {
            for xi in (x0 as i64)..=(x1 as i64) {
                let (x, y) = (xi as f64 + 0.5, yi as f64 + 0.5);
                let w0 = edge(p[1], p[2], x, y) / area;
                let w1 = edge(p[2], p[0], x, y) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0 {
                    self.put_z(xi, yi, z, c);
                }
            }
        }
    }

    /// A line `thickness` pixels wide (no z test).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), thickness: i64, c: Rgb<u8>) {
        self.line_z(a, b, thickness, None, c);
    }

    fn line_z(&mut self, a: (f64, f64), b: (f64, f64), thickness: i64, z: Option<f32>, c: Rgb<u8>) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as i64).clamp(1, 100_000);
        let r = thickness / 2;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = ((a.0 + t * (b.0 - a.0)).floor() as i64, (a.1 + t * (b.1 - a.1)).floor() as i64);
            for dy in -r..=(thickness - 1 - r) {
                for dx in -r..=(thickness - 1 - r) {
                    match z {
                        Some(z) => self.put_z(x + dx, y + dy, z, c),
                        None => self.put(x + dx, y + dy, c),
                    }
                }
            }
        }
    }

    fn disc(&mut self, center: (f64, f64), radius: f64, c: Rgb<u8>) {
        let r = radius.ceil() as i64;
        let (cx, cy) = (center.0.floor() as i64, center.1.floor() as i64);
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f64) <= radius * radius {
                    self.put(cx + dx, cy + dy, c);
                }
            }
        }
    }

    fn rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb<u8>) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.put(xx, yy, c);
            }
        }
    }

    /// Text in the built-in font, top-left at (x, y); returns the width drawn, pixels.
    fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb<u8>) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let rows = glyph(ch.to_ascii_uppercase());
            for (ry, bits) in rows.iter().enumerate() {
                for rx in 0..3 {
                    if bits & (0b100 >> rx) != 0 {
                        self.rect(cx + rx * TEXT_SCALE, y + ry as i64 * TEXT_SCALE, TEXT_SCALE, TEXT_SCALE, c);
                    }
                }
            }
            cx += 4 * TEXT_SCALE;
        }
        cx - x
    }
}

/// Width in pixels of `s` in the built-in font.
fn text_width(s: &str) -> i64 {
    s.chars().count() as i64 * 4 * TEXT_SCALE
}

/// Height in pixels of a line of text.
const TEXT_HEIGHT: i64 = 5 * TEXT_SCALE;

/// The 3×5 glyph of `c` (rows top to bottom, bit 2 = left column); unknown characters are blank.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '-' => [0, 0, 7, 0, 0],
        '.' => [0, 0, 0, 0, 2],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '%' => [5, 1, 2, 4, 5],
        '=' => [0, 7, 0, 7, 0],
        '+' => [0, 2, 7, 2, 0],
        _ => [0; 5],
    }
}

/// Orthographic world (x east, y north) → pixel mapping, north up.
#[derive(Debug, Clone, Copy)]
struct View {
    x_min: f64,
    y_max: f64,
    px_per_m: f64,
    left: f64,
    top: f64,
}

impl View {
    fn px(&self, x: f64, y: f64) -> (f64, f64) {
        (self.left + (x - self.x_min) * self.px_per_m, self.top + (self.y_max - y) * self.px_per_m)
    }
}

/// One story's slab of the plan: heights drawn (m) and its title.
#[derive(Debug, Clone)]
struct Slab {
    z_lo: f64,
    z_hi: f64,
    story: Option<chiro_hsg::NodeId>,
    title: String,
}

/// What [`plan_view`] drew, for the report and tests.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlanStats {
    /// Story panels drawn.
    pub panels: usize,
    /// Triangles filled (seen from above) or drawn as wall outlines.
    pub triangles_drawn: usize,
    /// Room vertices drawn.
    pub rooms_drawn: usize,
    /// Room–room connection edges drawn.
    pub connections_drawn: usize,
    /// Object vertices drawn.
    pub objects_drawn: usize,
}

/// The panel size in pixels when the plan is `extent_m` wide: at most `max_panel_px`, at most 40 px/m.
fn scale_for(extent_m: f64, max_panel_px: u32) -> f64 {
    if extent_m <= 0.0 || !extent_m.is_finite() { 40.0 } else { (f64::from(max_panel_px) / extent_m).min(40.0) }
}

/// A top-down plan of `mesh` (one panel per story of `graph`, ceilings cut away) with the room
/// graph over it: rooms as discs (blue room, green corridor, purple stairs) labelled with their
/// ids, doors between rooms as black lines, objects as small squares tied to their room.
/// Each panel is at most `max_panel_px` wide or high.
pub fn plan_view(mesh: MeshRef<'_>, graph: &SceneGraph, max_panel_px: u32) -> (RgbImage, PlanStats) {
    let mut stats = PlanStats::default();
    // Bounds of the mesh in x and y.
    let (mut lo, mut hi) = (Vector3::repeat(f64::INFINITY), Vector3::repeat(f64::NEG_INFINITY));
    for p in mesh.positions {
        let v = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if v.iter().all(|c| c.is_finite()) {
            lo = lo.inf(&v);
            hi = hi.sup(&v);
        }
    }
    if !lo.x.is_finite() {
        lo = Vector3::zeros();
        hi = Vector3::new(1.0, 1.0, 1.0);
    }
    // The slabs: one per story (floor − 0.3 m up to 0.3 m under its ceiling), else the whole mesh
    // up to 2 m above its lowest point.
    let mut stories: Vec<(f64, f64, chiro_hsg::NodeId)> = graph
        .layer_vertices(LayerId::STORIES)
        .filter_map(|v| match v.attributes {
            Attributes::Story { floor_z_m, ceiling_z_m, .. } => Some((floor_z_m, ceiling_z_m, v.id())),
            _ => None,
        })
        .collect();
    stories.sort_by(|a, b| a.0.total_cmp(&b.0));
    let slabs: Vec<Slab> = if stories.is_empty() {
        vec![Slab { z_lo: lo.z - 1.0, z_hi: lo.z + 2.0, story: None, title: "PLAN (NO STORY FOUND)".into() }]
    } else {
        stories
            .iter()
            .enumerate()
            .map(|(i, (f, c, id))| {
                let top = if c > f { (c - 0.3).max(f + 0.5) } else { f + 2.0 };
                Slab {
                    z_lo: if i == 0 { lo.z - 1.0 } else { f - 0.3 },
                    z_hi: top,
                    story: Some(*id),
                    title: format!("{id}  FLOOR Z {f:.1} M"),
                }
            })
            .collect()
    };
    let (ex, ey) = ((hi.x - lo.x).max(1.0), (hi.y - lo.y).max(1.0));
    let s = scale_for(ex.max(ey), max_panel_px);
    let margin = 12.0;
    let header = (TEXT_HEIGHT + 10) as f64;
    let panel_w = (ex * s + 2.0 * margin).ceil();
    let panel_h = (ey * s + 2.0 * margin + header).ceil();
    let legend_h = (TEXT_HEIGHT + 14) as f64;
    let width = (panel_w * slabs.len() as f64) as u32;
    let height = (panel_h + legend_h) as u32;
    let mut cv = Canvas::new(width, height);
    for (k, slab) in slabs.iter().enumerate() {
        let view =
            View { x_min: lo.x, y_max: hi.y, px_per_m: s, left: k as f64 * panel_w + margin, top: margin + header };
        cv.text((k as f64 * panel_w + margin) as i64, margin as i64 / 2, &slab.title, INK);
        // 1 m grid.
        let (gx0, gx1) = (lo.x.floor() as i64, hi.x.ceil() as i64);
        let (gy0, gy1) = (lo.y.floor() as i64, hi.y.ceil() as i64);
        for gx in gx0..=gx1 {
            if gx as f64 >= lo.x && gx as f64 <= hi.x {
                cv.line(view.px(gx as f64, lo.y), view.px(gx as f64, hi.y), 1, GRID);
            }
        }
        for gy in gy0..=gy1 {
            if gy as f64 >= lo.y && gy as f64 <= hi.y {
                cv.line(view.px(lo.x, gy as f64), view.px(hi.x, gy as f64), 1, GRID);
            }
        }
        // depth reset per panel is not needed: panels do not overlap.
        for t in mesh.triangles {
            let (Some(a), Some(b), Some(c)) = (
                mesh.positions.get(t[0] as usize),
                mesh.positions.get(t[1] as usize),
                mesh.positions.get(t[2] as usize),
            ) else {
                continue;
            };
            let zc = (f64::from(a[2]) + f64::from(b[2]) + f64::from(c[2])) / 3.0;
            if !(zc >= slab.z_lo && zc < slab.z_hi) {
                continue;
            }
            let color = {
                let mut acc = [0u32; 3];
                for i in t {
                    let c = mesh.colors.get(*i as usize).copied().unwrap_or([128, 128, 128]);
                    for (o, v) in acc.iter_mut().zip(c) {
                        *o += u32::from(v);
                    }
                }
                acc.map(|v| (v / 3) as u8)
            };
            let (va, vb, vc) = (to_v(a), to_v(b), to_v(c));
            let n = (vb - va).cross(&(vc - va));
            let nz = if n.norm() > 0.0 { (n.z / n.norm()).abs() } else { 0.0 };
            let shade = 0.7 + 0.3 * nz;
            let rgb = Rgb(color.map(|v| (f64::from(v) * shade) as u8));
            let p = [view.px(va.x, va.y), view.px(vb.x, vb.y), view.px(vc.x, vc.y)];
            if nz < 0.3 {
                // Near-vertical (walls, sides of furniture): seen edge-on from above, drawn as outlines.
                for (u, w) in [(p[0], p[1]), (p[1], p[2]), (p[2], p[0])] {
                    cv.line_z(u, w, 1, Some(zc as f32), rgb);
                }
            } else {
                cv.triangle(p, zc as f32, rgb);
            }
            stats.triangles_drawn += 1;
        }
        stats.panels += 1;
        // The room graph of this story.
        let rooms: Vec<(chiro_hsg::NodeId, (f64, f64), Rgb<u8>)> = graph
            .layer_vertices(LayerId::ROOMS)
            .filter(|v| slab.story.is_none() || graph.parent(v.id()) == slab.story)
            .map(|v| {
                let p = v.attributes.common().position;
                let color = match v.attributes {
                    Attributes::Room { room_kind: RoomKind::Corridor, .. } => CORRIDOR_COLOR,
                    Attributes::Room { room_kind: RoomKind::Stairs, .. } => STAIRS_COLOR,
                    _ => ROOM_COLOR,
                };
                (v.id(), view.px(p.x, p.y), color)
            })
            .collect();
        let at = |id: chiro_hsg::NodeId| rooms.iter().find(|r| r.0 == id).map(|r| r.1);
        for e in graph.edges() {
            if e.kind == EdgeKind::Connected
                && let (Some(a), Some(b)) = (at(e.source), at(e.target))
            {
                cv.line(a, b, 3, INK);
                stats.connections_drawn += 1;
            }
        }
        for v in graph.layer_vertices(LayerId::ENTITIES) {
            let Some(room) = graph.ancestor_in(v.id(), LayerId::ROOMS).and_then(at) else { continue };
            let p = v.attributes.common().position;
            let q = view.px(p.x, p.y);
            cv.line(room, q, 1, Rgb([120, 120, 120]));
            cv.rect(q.0 as i64 - 3, q.1 as i64 - 3, 7, 7, INK);
            cv.rect(q.0 as i64 - 2, q.1 as i64 - 2, 5, 5, Rgb([250, 200, 0]));
            stats.objects_drawn += 1;
        }
        for (id, p, color) in &rooms {
            cv.disc(*p, 9.0, INK);
            cv.disc(*p, 7.0, *color);
            let label = id.to_string();
            let (lx, ly) = (p.0 as i64 + 11, p.1 as i64 - TEXT_HEIGHT / 2);
            cv.rect(lx - 2, ly - 2, text_width(&label) + 2, TEXT_HEIGHT + 4, BACKGROUND);
            cv.text(lx, ly, &label, INK);
            stats.rooms_drawn += 1;
        }
        // Scale bar: 1 m and 5 m marks.
        let bar_m = if ex > 10.0 { 5.0 } else { 1.0 };
        let (bx, by) = (k as f64 * panel_w + margin, panel_h - 4.0);
        cv.line((bx, by), (bx + bar_m * s, by), 3, INK);
        cv.text((bx + bar_m * s + 6.0) as i64, (by - TEXT_HEIGHT as f64 / 2.0) as i64, &format!("{bar_m:.0} M"), INK);
    }
    // Legend.
    let ly = (panel_h + 6.0) as i64;
    let mut x = margin as i64;
    for (name, color) in [("ROOM", ROOM_COLOR), ("CORRIDOR", CORRIDOR_COLOR), ("STAIRS", STAIRS_COLOR)] {
        cv.disc((x as f64 + 6.0, ly as f64 + TEXT_HEIGHT as f64 / 2.0), 6.0, color);
        x += 16;
        x += cv.text(x, ly, name, INK) + 16;
    }
    cv.rect(x, ly + 1, 8, 8, Rgb([250, 200, 0]));
    x += 14;
    x += cv.text(x, ly, "OBJECT", INK) + 16;
    cv.line((x as f64, ly as f64 + 5.0), (x as f64 + 20.0, ly as f64 + 5.0), 3, INK);
    cv.text(x + 26, ly, "DOOR", INK);
    (cv.img, stats)
}

fn to_v(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

/// How a series is drawn in [`trajectory_view`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// A polyline through the points (time order).
    Line,
    /// One dot per point.
    Dots,
}

/// One trajectory: name, color, style and the points `(t s, position m)`.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Color.
    pub color: [u8; 3],
    /// Line or dots.
    pub style: Style,
    /// `(time s, position m)` in the world frame (x east, y north, z up).
    pub points: Vec<(f64, Vector3<f64>)>,
}

/// The trajectories from above (x–y, north up, equal axes, 1/5/10 m grid) and their height over
/// time below it, with a legend: `width` pixels wide.
pub fn trajectory_view(series: &[Series], width: u32) -> RgbImage {
    let finite = |p: &Vector3<f64>| p.iter().all(|c| c.is_finite());
    let all = || series.iter().flat_map(|s| s.points.iter()).filter(|(t, p)| t.is_finite() && finite(p));
    let (mut lo, mut hi) = (Vector3::repeat(f64::INFINITY), Vector3::repeat(f64::NEG_INFINITY));
    let (mut t0, mut t1) = (f64::INFINITY, f64::NEG_INFINITY);
    for (t, p) in all() {
        lo = lo.inf(p);
        hi = hi.sup(p);
        t0 = t0.min(*t);
        t1 = t1.max(*t);
    }
    if !lo.x.is_finite() {
        lo = Vector3::zeros();
        hi = Vector3::repeat(1.0);
        (t0, t1) = (0.0, 1.0);
    }
    let pad = 1.0;
    let (x0, x1, y0, y1) = (lo.x - pad, hi.x + pad, lo.y - pad, hi.y + pad);
    let margin = 40.0;
    let inner_w = f64::from(width.max(200)) - 2.0 * margin;
    let s = inner_w / (x1 - x0).max(1e-6);
    let top_h = (y1 - y0) * s;
    let z_h = 160.0;
    let legend_h = 30.0;
    let height = (margin + top_h + margin + z_h + margin + legend_h) as u32;
    let mut cv = Canvas::new(width.max(200), height);
    let view = View { x_min: x0, y_max: y1, px_per_m: s, left: margin, top: margin };
    // Grid at a step giving 5–20 lines.
    let span = (x1 - x0).max(y1 - y0);
    let step = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0]
        .into_iter()
        .find(|st| span / st <= 20.0)
        .unwrap_or(1000.0);
    let mut g = (x0 / step).ceil() * step;
    while g <= x1 {
        cv.line(view.px(g, y0), view.px(g, y1), 1, GRID);
        let (px, py) = view.px(g, y0);
        cv.text(px as i64 - text_width(&format!("{g:.0}")) / 2, py as i64 + 4, &format!("{g:.0}"), INK);
        g += step;
    }
    let mut g = (y0 / step).ceil() * step;
    while g <= y1 {
        cv.line(view.px(x0, g), view.px(x1, g), 1, GRID);
        let (px, py) = view.px(x0, g);
        let label = format!("{g:.0}");
        cv.text(px as i64 - text_width(&label) - 4, py as i64 - TEXT_HEIGHT / 2, &label, INK);
        g += step;
    }
    cv.text(margin as i64, 10, "TOP VIEW: X EAST / Y NORTH (M)", INK);
    // Height panel.
    let z_top = margin + top_h + margin;
    let (z0, z1) = (lo.z - 0.5, hi.z + 0.5);
    let zpx = |t: f64, z: f64| {
        (margin + (t - t0) / (t1 - t0).max(1e-6) * inner_w, z_top + (z1 - z) / (z1 - z0).max(1e-6) * z_h)
    };
    cv.text(margin as i64, z_top as i64 - TEXT_HEIGHT - 6, &format!("HEIGHT Z (M) OVER {:.0} S", t1 - t0), INK);
    for (z, label) in [(z0, format!("{z0:.1}")), (z1, format!("{z1:.1}"))] {
        let (px, py) = zpx(t0, z);
        cv.line((px, py), zpx(t1, z), 1, GRID);
        cv.text(px as i64 - text_width(&label) - 4, py as i64 - TEXT_HEIGHT / 2, &label, INK);
    }
    for sr in series {
        let c = Rgb(sr.color);
        let pts: Vec<&(f64, Vector3<f64>)> = sr.points.iter().filter(|(t, p)| t.is_finite() && finite(p)).collect();
        match sr.style {
            Style::Line => {
                for w in pts.windows(2) {
                    if let [a, b] = w {
                        cv.line(view.px(a.1.x, a.1.y), view.px(b.1.x, b.1.y), 2, c);
                        cv.line(zpx(a.0, a.1.z), zpx(b.0, b.1.z), 2, c);
                    }
                }
            }
            Style::Dots => {
                for (t, p) in &pts {
                    cv.disc(view.px(p.x, p.y), 2.5, c);
                    cv.disc(zpx(*t, p.z), 2.0, c);
                }
            }
        }
    }
    let ly = (z_top + z_h + margin) as i64;
    let mut x = margin as i64;
    for sr in series {
        cv.rect(x, ly + 2, 14, 6, Rgb(sr.color));
        x += 20;
        x += cv.text(x, ly, &sr.name, INK) + 20;
    }
    cv.img
}

#[cfg(test)]
mod tests {
    use super::*;
    use chiro_hsg::{Common, LayerId};
    use nalgebra::Point3;

    /// Positions, colors and triangles of a test mesh.
    type TestMesh = (Vec<[f32; 3]>, Vec<[u8; 3]>, Vec<[u32; 3]>);

    /// A 4 m × 2 m floor square at z = 0, two triangles, one color.
    fn floor() -> TestMesh {
        (
            vec![[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 2.0, 0.0], [0.0, 2.0, 0.0]],
            vec![[200, 10, 10]; 4],
            vec![[0, 1, 2], [0, 2, 3]],
        )
    }

    #[test]
    fn plan_fills_the_floor_and_draws_the_room_where_it_is() {
        let (p, c, t) = floor();
        let mut g = SceneGraph::new();
        let story = g
            .add_vertex(LayerId::STORIES, Attributes::story(Common { name: "S".into(), ..Common::default() }, 0.0, 2.5))
            .unwrap();
        let room = g
            .add_vertex(
                LayerId::ROOMS,
                Attributes::room(Common { position: Point3::new(1.0, 1.0, 1.0), ..Common::default() }, RoomKind::Room),
            )
            .unwrap();
        g.add_parent(story, room, chiro_types::Stamp::default()).unwrap();
        let (img, stats) = plan_view(MeshRef { positions: &p, colors: &c, triangles: &t }, &g, 400);
        assert_eq!(stats.panels, 1);
        assert_eq!(stats.triangles_drawn, 2);
        assert_eq!(stats.rooms_drawn, 1);
        // 4 m over at most 400 px, capped at 40 px/m: 40 px/m; the floor spans 160 × 80 px.
        let (margin, header) = (12.0, (TEXT_HEIGHT + 10) as f64);
        let px = |x: f64, y: f64| ((margin + x * 40.0) as u32, (margin + header + (2.0 - y) * 40.0) as u32);
        // Floor color (shaded by 0.7 + 0.3 · 1 = 1) inside, away from the room disc.
        let (fx, fy) = px(3.5, 0.5);
        assert_eq!(img.get_pixel(fx, fy).0, [200, 10, 10]);
        // The room disc is drawn at its position.
        let (rx, ry) = px(1.0, 1.0);
        assert_eq!(*img.get_pixel(rx, ry), ROOM_COLOR);
        // Outside the floor: background.
        let (ox, oy) = px(2.0, 2.2);
        assert_eq!(*img.get_pixel(ox, oy.min(img.height() - 1)), BACKGROUND);
    }

    #[test]
    fn plan_without_stories_is_one_panel_and_ceilings_are_cut() {
        let (mut p, c, t) = floor();
        // The same square lifted to 3 m is a ceiling above the 2 m slab: not drawn.
        for v in &mut p {
            v[2] = 3.0;
        }
        let (p0, c0, t0) = floor();
        let mut pos = p0.clone();
        pos.extend(p);
        let mut col = c0.clone();
        col.extend(c);
        let mut tri = t0.clone();
        tri.extend(t.iter().map(|t| t.map(|i| i + 4)));
        let (_, stats) = plan_view(MeshRef { positions: &pos, colors: &col, triangles: &tri }, &SceneGraph::new(), 300);
        assert_eq!(stats.panels, 1);
        assert_eq!(stats.triangles_drawn, 2, "the lifted square is above the slab");
    }

    #[test]
    fn trajectory_draws_each_series_in_its_color() {
        let line: Vec<(f64, Vector3<f64>)> =
            (0..=10).map(|i| (f64::from(i), Vector3::new(f64::from(i), 0.0, 1.0))).collect();
        let dots: Vec<(f64, Vector3<f64>)> =
            (0..=10).map(|i| (f64::from(i), Vector3::new(f64::from(i), 5.0, 2.0))).collect();
        let img = trajectory_view(
            &[
                Series { name: "truth".into(), color: [0, 0, 0], style: Style::Line, points: line },
                Series { name: "spp".into(), color: [255, 128, 0], style: Style::Dots, points: dots },
                Series {
                    name: "bad".into(),
                    color: [9, 9, 9],
                    style: Style::Line,
                    points: vec![(f64::NAN, Vector3::zeros())],
                },
            ],
            600,
        );
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count([255, 128, 0]) > 50, "dots drawn");
        assert!(count([0, 0, 0]) > 100, "line drawn");
        assert!(img.width() == 600 && img.height() > 200);
    }

    #[test]
    fn empty_inputs_give_an_image_not_a_panic() {
        let (img, stats) =
            plan_view(MeshRef { positions: &[], colors: &[], triangles: &[[0, 1, 2]] }, &SceneGraph::new(), 100);
        assert!(img.width() > 0 && stats.triangles_drawn == 0);
        let img = trajectory_view(&[], 300);
        assert!(img.height() > 0);
    }
}

//! The integrators: packaged raycasting ([`MergedIntegrator`]) and the per-pixel reference
//! ([`ReferenceIntegrator`]). Both see the same per-pixel measurements (see [`PixelPoint`]) and
//! fuse with the same per-voxel rule, so they differ only in how rays are formed.
//!
//! Per ray from camera centre `o` to surface point `p` with direction `d = (p − o)/|p − o|`, every
//! voxel the segment `[start, p + τ·d]` crosses (start = `o` when carving free space, else
//! `p − τ·d`) gets the measurement `sdf = (p − x)·d` (Eq. 9 along the ray), clamped to `≤ τ`
//! (Eq. 10; voxels more than τ behind the surface are not touched), with the ray's weight.

use chiro_types::{LabelMap, ProbabilityView, Role};
use rayon::prelude::*;

use crate::frame::DepthFrame;
use crate::hash::BlockMap;
use crate::layer::{Block, Layer, linear};
use crate::map::VolumetricMap;
use crate::rays::RayCache;
use crate::semantic::{SemanticBlock, SemanticLayer, log_likelihood_units};
use crate::voxel::{FusableVoxel, Measurement};
use crate::{BlockIndex, FreeSpace, GlobalVoxelIndex, TsdfConfig, TsdfError, VOXELS_PER_SIDE, WeightMode};

/// What one integration call did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IntegrationStats {
    /// Pixels fused into the static surface.
    pub pixels_integrated: usize,
    /// Pixels without a usable depth (0, 65535, NaN, ±inf, outside the ray length limits).
    pub pixels_invalid: usize,
    /// Pixels of time-varying classes, fused into the short-lived layer instead.
    pub pixels_time_varying: usize,
    /// Pixels of the sky role (never fused).
    pub pixels_sky: usize,
    /// Rays cast (one per pixel for the reference, one per bundle for the merged integrator).
    pub rays: usize,
    /// Blocks written (static layer).
    pub blocks_touched: usize,
    /// Voxel updates (measurements fused), all layers; filled by [`crate::ProjectiveIntegrator`].
    pub voxels_updated: usize,
}

/// One valid pixel turned into a world point.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct PixelPoint {
    /// World point, m.
    p: [f32; 3],
    /// Ray weight w_i (Eq. 11 constant or 1/z²).
    w: f32,
    color: [u8; 3],
    /// 0: invalid, 1: static, 2: time-varying, 3: sky.
    kind: u8,
    label: u8,
}

pub(crate) const KIND_INVALID: u8 = 0;
pub(crate) const KIND_STATIC: u8 = 1;
pub(crate) const KIND_DYNAMIC: u8 = 2;
pub(crate) const KIND_SKY: u8 = 3;
pub(crate) const GRAY: [u8; 3] = [128, 128, 128];

/// Per-frame constants.
#[derive(Debug, Clone, Copy)]
struct RayParams {
    origin: [f32; 3],
    voxel_size_m: f32,
    inv_voxel_size: f32,
    truncation_m: f32,
    max_weight: f32,
    dropoff: bool,
    free_space: FreeSpace,
    semantic_band_m: f32,
    stamp_ns: i64,
}

impl RayParams {
    fn new(cfg: &TsdfConfig, origin: [f32; 3], stamp_ns: i64, free_space: FreeSpace) -> Self {
        RayParams {
            origin,
            voxel_size_m: cfg.voxel_size_m as f32,
            inv_voxel_size: (1.0 / cfg.voxel_size_m) as f32,
            truncation_m: cfg.truncation_m as f32,
            max_weight: cfg.max_weight as f32,
            dropoff: cfg.weight_mode == WeightMode::InverseSquareDepth,
            free_space,
            semantic_band_m: (cfg.semantic_band_voxels * cfg.voxel_size_m) as f32,
            stamp_ns,
        }
    }

    /// The ray's segment in voxel units and its unit direction; `None` for a degenerate ray.
    #[inline]
    fn segment(&self, p: [f32; 3]) -> Option<([f32; 3], [f32; 3], [f32; 3])> {
        let d = sub(p, self.origin);
        let len = dot(d, d).sqrt();
        if len.is_nan() || len <= 1e-6 {
            return None;
        }
        let dir = scale(d, 1.0 / len);
        let back = if self.free_space == FreeSpace::Band { self.truncation_m.min(len) } else { len };
        let a = scale(sub(p, scale(dir, back)), self.inv_voxel_size);
        let b = scale(add(p, scale(dir, self.truncation_m)), self.inv_voxel_size);
        Some((a, b, dir))
    }

    /// `true` when voxel `v` lies in the ray's truncation band (its distance is below τ).
    #[inline]
    fn in_band(&self, v: [i32; 3], p: [f32; 3], dir: [f32; 3]) -> bool {
        let x = [
            (v[0] as f32 + 0.5) * self.voxel_size_m,
            (v[1] as f32 + 0.5) * self.voxel_size_m,
            (v[2] as f32 + 0.5) * self.voxel_size_m,
        ];
        dot(sub(p, x), dir) < self.truncation_m
    }

    /// The measurement a ray makes at a voxel; `None` more than τ behind the surface.
    #[inline]
    fn measure(
        &self,
        v: [i32; 3],
        p: [f32; 3],
        dir: [f32; 3],
        w: f32,
        color: [u8; 3],
        label: u8,
    ) -> Option<Measurement> {
        let x = [
            (v[0] as f32 + 0.5) * self.voxel_size_m,
            (v[1] as f32 + 0.5) * self.voxel_size_m,
            (v[2] as f32 + 0.5) * self.voxel_size_m,
        ];
        let sdf = dot(sub(p, x), dir);
        let tau = self.truncation_m;
        if sdf < -tau || !sdf.is_finite() {
            return None;
        }
        let mut weight = w;
        if self.dropoff && sdf < -self.voxel_size_m {
            weight *= (tau + sdf) / (tau - self.voxel_size_m);
        }
        if weight.is_nan() || weight <= 0.0 {
            return None;
        }
        Some(Measurement {
            sdf_m: sdf.min(tau),
            weight,
            color,
            near_surface: sdf < tau,
            free_limit_m: tau * (1.0 - 1e-4),
            label,
            stamp_ns: self.stamp_ns,
        })
    }
}

#[inline]
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Largest voxel coordinate magnitude a ray may reach (keeps i32 arithmetic far from overflow).
const MAX_VOXEL_COORD: f32 = 1.0e8;

/// `x.floor() as i32` without the libm call (the baseline x86-64 target has no SSE4.1 `roundss`):
/// exact for finite `|x| < 2³¹`, which every caller checks first.
#[inline(always)]
pub(crate) fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    if (t as f32) > x { t - 1 } else { t }
}

/// [`floor_i32`] for `x` checked finite with `|x| <` [`MAX_VOXEL_COORD`]: the truncation has no
/// saturation to handle, so a loop of them compiles to SIMD (`cvttps2dq`).
#[inline(always)]
pub(crate) fn floor_in_range(x: f32) -> i32 {
    debug_assert!(x.abs() < MAX_VOXEL_COORD);
    // SAFETY: callers pass finite x with |x| < 1e8, which truncates to a value in i32's range.
    let t = unsafe { x.to_int_unchecked::<i32>() };
    if (t as f32) > x { t - 1 } else { t }
}

/// `true` when every coordinate is finite and under [`MAX_VOXEL_COORD`] in magnitude.
#[inline(always)]
pub(crate) fn in_voxel_range(p: [f32; 3]) -> bool {
    p[0].abs() < MAX_VOXEL_COORD && p[1].abs() < MAX_VOXEL_COORD && p[2].abs() < MAX_VOXEL_COORD
}

/// Visits every voxel the segment `a → b` (voxel units) passes through, in order (Amanatides &
/// Woo). Never steps past `b`'s voxel on any axis, so it always terminates.
#[inline]
pub(crate) fn traverse(a: [f32; 3], b: [f32; 3], f: impl FnMut([i32; 3])) {
    if a.iter().chain(b.iter()).any(|c| c.is_nan() || c.abs() >= MAX_VOXEL_COORD) {
        return;
    }
    let v = [floor_i32(a[0]), floor_i32(a[1]), floor_i32(a[2])];
    let end = [floor_i32(b[0]), floor_i32(b[1]), floor_i32(b[2])];
    traverse_floored(a, b, v, end, f);
}

/// [`traverse`] once `a` and `b` are checked finite and under [`MAX_VOXEL_COORD`] in magnitude,
/// with `v` and `end` their voxels (floors).
#[inline]
pub(crate) fn traverse_floored(a: [f32; 3], b: [f32; 3], mut v: [i32; 3], end: [i32; 3], mut f: impl FnMut([i32; 3])) {
    let d = sub(b, a);
    if (0..3).all(|i| (end[i] - v[i]).abs() <= 1) {
        if (0..3).filter(|&i| end[i] != v[i]).count() <= 1 {
            // One boundary or none: the walk below visits `v` and then `end` whatever the order.
            f(v);
            if end != v {
                f(end);
            }
            return;
        }
        // A short segment (a truncation band against blocks) crosses at most one boundary per
        // axis: visit the crossings in the order of their ray parameter, ties to the lower axis,
        // which is the order the general walk below takes.
        let mut t = [f32::INFINITY; 3];
        for i in 0..3 {
            if end[i] > v[i] {
                t[i] = (v[i] as f32 + 1.0 - a[i]) / d[i];
            } else if end[i] < v[i] {
                t[i] = (v[i] as f32 - a[i]) / d[i];
            }
        }
        let mut order = [0usize, 1, 2];
        order.sort_by(|&i, &j| t[i].partial_cmp(&t[j]).unwrap_or(std::cmp::Ordering::Equal).then(i.cmp(&j)));
        f(v);
        for i in order {
            if end[i] != v[i] {
                v[i] = end[i];
                f(v);
            }
        }
        return;
    }
    traverse_long(a, v, end, d, f);
}

/// The general walk of [`traverse`] from voxel `v` to `end`.
#[inline]
fn traverse_long(a: [f32; 3], mut v: [i32; 3], end: [i32; 3], d: [f32; 3], mut f: impl FnMut([i32; 3])) {
    let mut step = [0i32; 3];
    let mut t_max = [f32::INFINITY; 3];
    let mut t_delta = [f32::INFINITY; 3];
    for i in 0..3 {
        if end[i] > v[i] {
            step[i] = 1;
            t_max[i] = (v[i] as f32 + 1.0 - a[i]) / d[i];
            t_delta[i] = 1.0 / d[i];
        } else if end[i] < v[i] {
            step[i] = -1;
            t_max[i] = (v[i] as f32 - a[i]) / d[i];
            t_delta[i] = -1.0 / d[i];
        }
    }
    f(v);
    let steps = (end[0] - v[0]).abs() + (end[1] - v[1]).abs() + (end[2] - v[2]).abs();
    for _ in 0..steps {
        let mut axis = 3;
        let mut best = f32::INFINITY;
        for i in 0..3 {
            if v[i] != end[i] && (axis == 3 || t_max[i] < best) {
                axis = i;
                best = t_max[i];
            }
        }
        let Some(i) = (axis < 3).then_some(axis) else { break };
        v[i] += step[i];
        t_max[i] += t_delta[i];
        f(v);
    }
}

/// Clips the segment `a → b` (voxel units) to a block's voxel box; `None` if it misses.
#[inline]
fn clip_to_block(a: [f32; 3], b: [f32; 3], block: BlockIndex) -> Option<([f32; 3], [f32; 3])> {
    const EPS: f32 = 1e-4;
    let side = VOXELS_PER_SIDE as f32;
    let lo = [block.x as f32 * side - EPS, block.y as f32 * side - EPS, block.z as f32 * side - EPS];
    let d = sub(b, a);
    let (mut t0, mut t1) = (0.0f32, 1.0f32);
    for i in 0..3 {
        let hi = lo[i] + side + 2.0 * EPS;
        if d[i].abs() < 1e-12 {
            if a[i] < lo[i] || a[i] > hi {
                return None;
            }
        } else {
            let (ta, tb) = ((lo[i] - a[i]) / d[i], (hi - a[i]) / d[i]);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    (t0 <= t1).then(|| (add(a, scale(d, t0)), add(a, scale(d, t1))))
}

/// How the pixels of a frame are classified (static / time-varying / sky) from the semantics.
pub(crate) struct Semantics<'a> {
    pub(crate) probs: ProbabilityView<'a>,
    /// Role of each class.
    pub(crate) roles: Vec<Option<Role>>,
}

impl Semantics<'_> {
    /// The probability-image pixel for a depth pixel (the network may run at another size).
    #[inline]
    pub(crate) fn pixel(&self, x: u32, y: u32, w: u32, h: u32) -> (u32, u32) {
        let px = (u64::from(x) * u64::from(self.probs.width()) / u64::from(w)) as u32;
        let py = (u64::from(y) * u64::from(self.probs.height()) / u64::from(h)) as u32;
        (px, py)
    }
}

pub(crate) fn check_semantics<'a>(
    map: &VolumetricMap,
    frame: &DepthFrame,
    probs: Option<&ProbabilityView<'a>>,
) -> Result<Option<Semantics<'a>>, TsdfError> {
    let stamp_ns = frame.stamp.as_nanos();
    let Some(probs) = probs else { return Ok(None) };
    let Some(label_map) = map.label_map() else { return Err(TsdfError::NoSemantics { stamp_ns }) };
    if probs.classes() != label_map.len() {
        return Err(TsdfError::Classes { stamp_ns, found: probs.classes(), expected: label_map.len() });
    }
    Ok(Some(Semantics { probs: *probs, roles: roles_of(label_map) }))
}

fn roles_of(label_map: &LabelMap) -> Vec<Option<Role>> {
    (0..label_map.len()).map(|c| label_map.role(chiro_types::Label(u8::try_from(c).unwrap_or(u8::MAX)))).collect()
}

/// Turns every pixel into a [`PixelPoint`] (rows in parallel; the result does not depend on the
/// thread count).
fn pixel_points(
    cfg: &TsdfConfig,
    frame: &DepthFrame,
    rays: &RayCache,
    sem: Option<&Semantics>,
    out: &mut Vec<PixelPoint>,
) -> [f32; 3] {
    let (w, h) = (frame.camera.width, frame.camera.height);
    let iso = frame.world_from_camera.isometry();
    let r = iso.rotation.to_rotation_matrix();
    let rm = r.matrix();
    let rot = [
        [rm[(0, 0)] as f32, rm[(0, 1)] as f32, rm[(0, 2)] as f32],
        [rm[(1, 0)] as f32, rm[(1, 1)] as f32, rm[(1, 2)] as f32],
        [rm[(2, 0)] as f32, rm[(2, 1)] as f32, rm[(2, 2)] as f32],
    ];
    let t = iso.translation.vector;
    let t = [t.x as f32, t.y as f32, t.z as f32];
    let (min_z, max_z) = (cfg.min_ray_length_m as f32, cfg.max_ray_length_m as f32);
    let inverse_square = cfg.weight_mode == WeightMode::InverseSquareDepth;
    out.clear();
    out.resize(w as usize * h as usize, PixelPoint::default());
    out.par_chunks_mut(w as usize).enumerate().for_each_init(Vec::new, |depth_row, (y, row)| {
        let y = y as u32;
        frame.depth.row_metres(y, depth_row);
        let color_row = frame.color.as_ref().and_then(|c| c.row_bytes(y));
        let dirs = rays.row(y as usize, w as usize);
        for (x, ((pp, &z), dir)) in row.iter_mut().zip(depth_row.iter()).zip(dirs).enumerate() {
            // Ray length limits apply to the depth (z), as Open3D's depth_max does.
            if !(z >= min_z && z <= max_z && dir[0].is_finite()) {
                continue;
            }
            let pc = [dir[0] * z, dir[1] * z, dir[2] * z];
            let p = [
                rot[0][0] * pc[0] + rot[0][1] * pc[1] + rot[0][2] * pc[2] + t[0],
                rot[1][0] * pc[0] + rot[1][1] * pc[1] + rot[1][2] * pc[2] + t[1],
                rot[2][0] * pc[0] + rot[2][1] * pc[1] + rot[2][2] * pc[2] + t[2],
            ];
            let color = color_row.and_then(|c| c.get(3 * x..3 * x + 3)).map_or(GRAY, |c| [c[0], c[1], c[2]]);
            let (mut kind, mut label) = (KIND_STATIC, 0u8);
            if let Some(s) = sem {
                let (px, py) = s.pixel(x as u32, y, w, h);
                if let Some((l, _)) = s.probs.argmax(px, py) {
                    label = l.0;
                    match s.roles.get(usize::from(l.0)).copied().flatten() {
                        Some(role) if role.is_time_varying() => kind = KIND_DYNAMIC,
                        Some(Role::Sky) => kind = KIND_SKY,
                        _ => {}
                    }
                }
            }
            let wgt = if inverse_square { 1.0 / (z * z) } else { 1.0 };
            *pp = PixelPoint { p, w: wgt, color, kind, label };
        }
    });
    t
}

fn count_kinds(points: &[PixelPoint], stats: &mut IntegrationStats) {
    for p in points {
        match p.kind {
            KIND_STATIC => stats.pixels_integrated += 1,
            KIND_DYNAMIC => stats.pixels_time_varying += 1,
            KIND_SKY => stats.pixels_sky += 1,
            KIND_INVALID => stats.pixels_invalid += 1,
            _ => {}
        }
    }
}

/// The simple reference: one ray per valid pixel, fused sequentially in pixel order.
#[derive(Debug)]
pub struct ReferenceIntegrator {
    cfg: TsdfConfig,
    rays: RayCache,
    points: Vec<PixelPoint>,
    ll: Vec<i16>,
}

impl ReferenceIntegrator {
    /// An integrator for maps built with `cfg`.
    pub fn new(cfg: TsdfConfig) -> Self {
        ReferenceIntegrator { cfg, rays: RayCache::default(), points: Vec::new(), ll: Vec::new() }
    }

    /// Fuses one frame (and, with a semantic map, its class probabilities).
    pub fn integrate(
        &mut self,
        map: &mut VolumetricMap,
        frame: &DepthFrame,
        probabilities: Option<&ProbabilityView>,
    ) -> Result<IntegrationStats, TsdfError> {
        frame.validate()?;
        let sem = check_semantics(map, frame, probabilities)?;
        self.rays.update(&frame.camera);
        let origin = pixel_points(&self.cfg, frame, &self.rays, sem.as_ref(), &mut self.points);
        let mut stats = IntegrationStats::default();
        count_kinds(&self.points, &mut stats);
        let stat_params = RayParams::new(&self.cfg, origin, frame.stamp.as_nanos(), self.cfg.free_space);
        let dyn_params = RayParams { free_space: FreeSpace::Band, ..stat_params };
        let (tsdf, mut semantic, dynamic) = map.layers_mut();
        // Blocks that existed before this frame (where `AllocatedBlocks` marks free space).
        let existing: BlockMap<BlockIndex, ()> = if stat_params.free_space == FreeSpace::AllocatedBlocks {
            tsdf.sorted_indices().into_iter().map(|k| (k, ())).collect()
        } else {
            BlockMap::default()
        };
        tsdf.next_generation();
        dynamic.next_generation();
        let mut touched = BlockMap::<BlockIndex, ()>::default();
        let width = frame.camera.width.max(1);
        for (i, pp) in self.points.iter().enumerate() {
            let is_static = pp.kind == KIND_STATIC;
            if !is_static && pp.kind != KIND_DYNAMIC {
                continue;
            }
            let params = if is_static { &stat_params } else { &dyn_params };
            let Some((a, b, dir)) = params.segment(pp.p) else { continue };
            stats.rays += 1;
            let have_ll = if let (true, Some(s)) = (is_static, sem.as_ref()) {
                let (x, y) = ((i as u32) % width, (i as u32) / width);
                let (px, py) = s.pixel(x, y, width, frame.camera.height);
                log_likelihood_units(
                    (0..s.probs.classes()).map(|c| s.probs.get(c, px, py).unwrap_or(0.0)),
                    &mut self.ll,
                );
                true
            } else {
                false
            };
            traverse(a, b, |v| {
                let Some(m) = params.measure(v, pp.p, dir, pp.w, pp.color, pp.label) else { return };
                let gv = GlobalVoxelIndex::new(v[0], v[1], v[2]);
                if params.free_space == FreeSpace::AllocatedBlocks
                    && !params.in_band(v, pp.p, dir)
                    && !existing.contains_key(&gv.block())
                {
                    return;
                }
                if is_static {
                    tsdf.voxel_mut(gv).fuse(&m, params.max_weight);
                    touched.insert(gv.block(), ());
                    if let (true, Some(sl)) =
                        (have_ll && m.sdf_m.abs() <= params.semantic_band_m, semantic.as_deref_mut())
                    {
                        sl.block_or_new(gv.block()).fuse(linear(gv.local()), &self.ll);
                    }
                } else {
                    dynamic.voxel_mut(gv).fuse(&m, params.max_weight);
                }
            });
        }
        stats.blocks_touched = touched.len();
        map.expire_dynamic(frame.stamp);
        Ok(stats)
    }
}

/// One packaged ray: the points of a frame that end in the same voxel, averaged.
#[derive(Debug, Clone, Copy, Default)]
struct Bundle {
    /// Weighted sum of points, then (after [`finish`]) their mean.
    p: [f32; 3],
    /// Sum of the point weights: the bundle's ray weight.
    w: f32,
    color_sum: [f32; 3],
    color: [u8; 3],
    label: u8,
    dynamic: bool,
}

/// Packs a voxel index (±2²⁰ voxels per axis) and the layer (static/dynamic) into a key.
#[inline]
fn bundle_key(p: [f32; 3], inv_voxel: f32, dynamic: bool) -> Option<u64> {
    const HALF: i64 = 1 << 20;
    let mut key = u64::from(dynamic);
    for c in p {
        let v = (c * inv_voxel).floor();
        if v.is_nan() || v.abs() >= HALF as f32 {
            return None;
        }
        key = (key << 21) | ((v as i64 + HALF) as u64);
    }
    Some(key)
}

#[inline]
pub(crate) fn block_key(b: BlockIndex) -> u64 {
    const HALF: i64 = 1 << 20;
    let f = |c: i32| ((i64::from(c) + HALF) as u64) & ((1 << 21) - 1);
    (f(b.x) << 42) | (f(b.y) << 21) | f(b.z)
}

#[inline]
pub(crate) fn block_of_key(k: u64) -> BlockIndex {
    const HALF: i64 = 1 << 20;
    let f = |s: u32| (((k >> s) & ((1 << 21) - 1)) as i64 - HALF) as i32;
    BlockIndex::new(f(42), f(21), f(0))
}

/// Bundles handed to the ray caster per rayon task (fixed, so the work split does not depend on
/// the thread count).
const BUNDLES_PER_TASK: usize = 2048;

/// The paper's packaged raycasting (voxblox's "merged" integrator): the frame's points are
/// bundled per end voxel, each bundle's points, colors and class probabilities averaged
/// (weighted by the point weights), and one ray cast per bundle with the bundle's summed weight.
///
/// Parallel with rayon and deterministic: the rays are grouped by the blocks they cross and each
/// block is written by one task, applying its rays in bundle order, so the volume is
/// byte-identical for any thread count.
#[derive(Debug)]
pub struct MergedIntegrator {
    cfg: TsdfConfig,
    rays: RayCache,
    points: Vec<PixelPoint>,
    bundles: Vec<Bundle>,
    /// Quantised log-likelihoods per bundle (classes × bundles), static bundles only.
    ll: Vec<i16>,
    prob_sum: Vec<f32>,
    index: BlockMap<u64, u32>,
    pairs: Vec<(u64, u32)>,
}

impl MergedIntegrator {
    /// An integrator for maps built with `cfg`.
    pub fn new(cfg: TsdfConfig) -> Self {
        MergedIntegrator {
            cfg,
            rays: RayCache::default(),
            points: Vec::new(),
            bundles: Vec::new(),
            ll: Vec::new(),
            prob_sum: Vec::new(),
            index: BlockMap::default(),
            pairs: Vec::new(),
        }
    }

    /// Fuses one frame (and, with a semantic map, its class probabilities).
    pub fn integrate(
        &mut self,
        map: &mut VolumetricMap,
        frame: &DepthFrame,
        probabilities: Option<&ProbabilityView>,
    ) -> Result<IntegrationStats, TsdfError> {
        frame.validate()?;
        let sem = check_semantics(map, frame, probabilities)?;
        self.rays.update(&frame.camera);
        let origin = pixel_points(&self.cfg, frame, &self.rays, sem.as_ref(), &mut self.points);
        let mut stats = IntegrationStats::default();
        count_kinds(&self.points, &mut stats);
        self.bundle(frame, sem.as_ref());
        stats.rays = self.bundles.len();

        let stat_params = RayParams::new(&self.cfg, origin, frame.stamp.as_nanos(), self.cfg.free_space);
        let dyn_params = RayParams { free_space: FreeSpace::Band, ..stat_params };
        let classes = sem.as_ref().map_or(0, |s| s.probs.classes());
        let (tsdf, semantic, dynamic) = map.layers_mut();
        let semantic = if sem.is_some() { semantic } else { None };
        stats.blocks_touched =
            fuse_bundles(tsdf, semantic, &self.bundles, &self.ll, classes, &stat_params, false, &mut self.pairs);
        fuse_bundles(dynamic, None, &self.bundles, &[], 0, &dyn_params, true, &mut self.pairs);
        map.expire_dynamic(frame.stamp);
        Ok(stats)
    }

    /// Groups the points by end voxel, in pixel order (so bundle order and every sum are the
    /// same on every run).
    fn bundle(&mut self, frame: &DepthFrame, sem: Option<&Semantics>) {
        let inv_voxel = (1.0 / self.cfg.voxel_size_m) as f32;
        let classes = sem.map_or(0, |s| s.probs.classes());
        let (w, h) = (frame.camera.width, frame.camera.height);
        self.bundles.clear();
        self.index.clear();
        self.prob_sum.clear();
        let mut last: Option<(u64, u32)> = None;
        for (i, pp) in self.points.iter().enumerate() {
            if pp.kind != KIND_STATIC && pp.kind != KIND_DYNAMIC {
                continue;
            }
            let dynamic = pp.kind == KIND_DYNAMIC;
            let Some(key) = bundle_key(pp.p, inv_voxel, dynamic) else { continue };
            let b = match last {
                Some((k, b)) if k == key => b,
                _ => {
                    let next = self.bundles.len() as u32;
                    let b = *self.index.entry(key).or_insert(next);
                    if b == next {
                        self.bundles.push(Bundle { label: pp.label, dynamic, ..Bundle::default() });
                        self.prob_sum.resize(self.prob_sum.len() + classes, 0.0);
                    }
                    last = Some((key, b));
                    b
                }
            };
            let Some(bundle) = self.bundles.get_mut(b as usize) else { continue };
            for k in 0..3 {
                bundle.p[k] += pp.w * pp.p[k];
                bundle.color_sum[k] += pp.w * f32::from(pp.color[k]);
            }
            bundle.w += pp.w;
            if let (Some(s), false) = (sem, dynamic) {
                let (x, y) = ((i as u32) % w, (i as u32) / w);
                let (px, py) = s.pixel(x, y, w, h);
                let base = b as usize * classes;
                if let Some(dst) = self.prob_sum.get_mut(base..base + classes) {
                    for (c, d) in dst.iter_mut().enumerate() {
                        *d += pp.w * s.probs.get(c, px, py).unwrap_or(0.0);
                    }
                }
            }
        }
        for b in &mut self.bundles {
            let inv = 1.0 / b.w;
            b.p = scale(b.p, inv);
            b.color = [
                (b.color_sum[0] * inv).round().clamp(0.0, 255.0) as u8,
                (b.color_sum[1] * inv).round().clamp(0.0, 255.0) as u8,
                (b.color_sum[2] * inv).round().clamp(0.0, 255.0) as u8,
            ];
        }
        self.ll.clear();
        if classes > 0 {
            let mut tmp = Vec::with_capacity(classes);
            for (b, probs) in self.bundles.iter().zip(self.prob_sum.chunks_exact(classes)) {
                let inv = 1.0 / b.w;
                log_likelihood_units(probs.iter().map(|p| p * inv), &mut tmp);
                self.ll.extend_from_slice(&tmp);
            }
        }
    }
}

/// A block's share of one frame: the block (taken out of its layer), its semantic block, and its
/// range in the sorted (block, bundle) pairs.
struct BlockTask<V> {
    index: BlockIndex,
    block: Block<V>,
    semantic: Option<SemanticBlock>,
    pairs: std::ops::Range<usize>,
    changed: bool,
}

/// Casts the bundles of one layer (static or time-varying) with one writer per block; returns
/// the number of blocks written.
#[allow(clippy::too_many_arguments)]
fn fuse_bundles<V: FusableVoxel>(
    layer: &mut Layer<V>,
    mut semantic: Option<&mut SemanticLayer>,
    bundles: &[Bundle],
    ll: &[i16],
    classes: usize,
    params: &RayParams,
    dynamic: bool,
    pairs: &mut Vec<(u64, u32)>,
) -> usize {
    let generation = layer.next_generation();
    let allocated_only = params.free_space == FreeSpace::AllocatedBlocks;
    let existing: &Layer<V> = layer;
    // 1. Which blocks each ray crosses (chunks of fixed size, concatenated in order); with
    // `AllocatedBlocks`, free space only in blocks that existed before this frame.
    let chunks: Vec<Vec<(u64, u32)>> = bundles
        .par_chunks(BUNDLES_PER_TASK)
        .enumerate()
        .map(|(ci, chunk)| {
            let mut out = Vec::with_capacity(chunk.len() * 2);
            for (j, b) in chunk.iter().enumerate() {
                if b.dynamic != dynamic {
                    continue;
                }
                let id = (ci * BUNDLES_PER_TASK + j) as u32;
                let Some((a, e, dir)) = params.segment(b.p) else { continue };
                let mut last = None;
                traverse(a, e, |v| {
                    let bi = GlobalVoxelIndex::new(v[0], v[1], v[2]).block();
                    if last != Some(bi) {
                        if allocated_only && !params.in_band(v, b.p, dir) && existing.block(bi).is_none() {
                            return;
                        }
                        last = Some(bi);
                        out.push((block_key(bi), id));
                    }
                });
            }
            out
        })
        .collect();
    pairs.clear();
    for c in chunks {
        pairs.extend_from_slice(&c);
    }
    // (block, bundle) pairs are unique up to a ray re-entering a block, which the dedup removes.
    pairs.par_sort_unstable();
    pairs.dedup();
    if pairs.is_empty() {
        return 0;
    }
    // 2. Take each crossed block out of the layer (allocating new ones) in sorted order.
    let mut tasks: Vec<BlockTask<V>> = Vec::new();
    let mut start = 0;
    while start < pairs.len() {
        let key = pairs[start].0;
        let mut end = start + 1;
        while end < pairs.len() && pairs[end].0 == key {
            end += 1;
        }
        let index = block_of_key(key);
        let block = layer.take_block(index).unwrap_or_else(|| Block::new(generation));
        let sem_block = semantic.as_deref_mut().and_then(|s| s.take_block(index));
        tasks.push(BlockTask { index, block, semantic: sem_block, pairs: start..end, changed: false });
        start = end;
    }
    // 3. One writer per block.
    let pairs_ref: &[(u64, u32)] = pairs;
    let with_semantics = semantic.is_some() && classes > 0;
    tasks.par_iter_mut().for_each(|task| {
        let free_here = !allocated_only || task.block.generation() < generation;
        let voxels = task.block.voxels_mut();
        let base = [task.index.x * 8, task.index.y * 8, task.index.z * 8];
        for &(_, id) in pairs_ref.get(task.pairs.clone()).unwrap_or(&[]) {
            let Some(b) = bundles.get(id as usize) else { continue };
            let Some((a, e, dir)) = params.segment(b.p) else { continue };
            let Some((ca, ce)) = clip_to_block(a, e, task.index) else { continue };
            let bundle_ll =
                if with_semantics { ll.get(id as usize * classes..(id as usize + 1) * classes) } else { None };
            traverse(ca, ce, |v| {
                let local = [v[0] - base[0], v[1] - base[1], v[2] - base[2]];
                if local.iter().any(|&c| !(0..8).contains(&c)) {
                    return;
                }
                if !free_here && !params.in_band(v, b.p, dir) {
                    return;
                }
                let Some(m) = params.measure(v, b.p, dir, b.w, b.color, b.label) else { return };
                let lin = linear([local[0] as usize, local[1] as usize, local[2] as usize]);
                if let Some(vox) = voxels.get_mut(lin) {
                    vox.fuse(&m, params.max_weight);
                    task.changed = true;
                }
                if let (Some(l), true) = (bundle_ll, m.sdf_m.abs() <= params.semantic_band_m) {
                    task.semantic.get_or_insert_with(|| SemanticBlock::new(classes)).fuse(lin, l);
                }
            });
        }
        if task.changed {
            task.block.touch(generation);
        }
    });
    // 4. Put them back.
    let mut written = 0;
    for task in tasks {
        written += usize::from(task.changed);
        // A block no ray voxel landed in (clipping at a corner) is not kept if it is new.
        if task.changed || task.block.generation() < generation {
            layer.put_block(task.index, task.block);
        }
        if let (Some(s), Some(sb)) = (semantic.as_deref_mut(), task.semantic) {
            s.put_block(task.index, sb);
        }
    }
    written
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn traversal_visits_a_connected_path_to_the_end() {
        let mut seen = Vec::new();
        traverse([0.5, 0.5, 0.5], [3.7, -2.2, 0.9], |v| seen.push(v));
        assert_eq!(seen.first(), Some(&[0, 0, 0]));
        assert_eq!(seen.last(), Some(&[3, -3, 0]));
        for w in seen.windows(2) {
            let d: i32 = (0..3).map(|i| (w[1][i] - w[0][i]).abs()).sum();
            assert_eq!(d, 1, "{seen:?}");
        }
        let mut n = 0;
        traverse([f32::NAN, 0.0, 0.0], [1.0, 1.0, 1.0], |_| n += 1);
        assert_eq!(n, 0);
    }

    #[test]
    fn the_short_segment_path_visits_what_the_general_walk_visits() {
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 40) as f32 / (1u64 << 24) as f32
        };
        let mut short = 0;
        for _ in 0..20_000 {
            let a = [next() * 6.0 - 3.0, next() * 6.0 - 3.0, next() * 6.0 - 3.0];
            let b = [a[0] + next() * 2.4 - 1.2, a[1] + next() * 2.4 - 1.2, a[2] + next() * 2.4 - 1.2];
            let (mut fast, mut general) = (Vec::new(), Vec::new());
            traverse(a, b, |v| fast.push(v));
            let v = a.map(floor_i32);
            let end = b.map(floor_i32);
            short += usize::from((0..3).all(|i| (end[i] - v[i]).abs() <= 1));
            traverse_long(a, v, end, sub(b, a), |v| general.push(v));
            assert_eq!(fast, general, "{a:?} -> {b:?}");
        }
        assert!(short > 10_000, "{short}");
    }

    #[test]
    fn block_keys_round_trip() {
        for b in [BlockIndex::new(0, 0, 0), BlockIndex::new(-5, 7, -1000), BlockIndex::new(9999, -9999, 3)] {
            assert_eq!(block_of_key(block_key(b)), b);
        }
        let mut keys = [BlockIndex::new(1, 0, 0), BlockIndex::new(-1, 5, 5), BlockIndex::new(0, -3, 2)];
        let mut packed: Vec<u64> = keys.iter().map(|b| block_key(*b)).collect();
        keys.sort();
        packed.sort();
        assert_eq!(packed.iter().map(|k| block_of_key(*k)).collect::<Vec<_>>(), keys.to_vec());
    }

    #[test]
    fn clipping_keeps_the_part_inside() {
        let (a, b) = clip_to_block([-4.0, 4.0, 4.0], [12.0, 4.0, 4.0], BlockIndex::new(0, 0, 0)).unwrap();
        assert!(a[0].abs() < 1e-3 && (b[0] - 8.0).abs() < 1e-3);
        assert!(clip_to_block([-4.0, 20.0, 4.0], [12.0, 20.0, 4.0], BlockIndex::new(0, 0, 0)).is_none());
    }
}

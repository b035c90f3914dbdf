//! The projective per-block integrator ([`ProjectiveIntegrator`]): what KinectFusion, Open3D's
//! VoxelBlockGrid and nvblox do. Blocks are allocated from the depth points' truncation bands
//! (bundled per block, sorted, deduplicated); then every voxel of every block to update is
//! projected into the depth image and fused with the measurement of the pixel it lands on.
//!
//! Per voxel centre `x` (camera frame) landing on pixel `q` with depth `z` and unit ray `d`, the
//! measurement is the reference's: `sdf = (p − x)·d` with `p = z·r(q)` the pixel's point — the
//! distance along the pixel's ray, as [`crate::ReferenceIntegrator`] computes it for the voxels
//! its rays cross — clamped at τ, skipped below −τ, with the pixel's weight (Eq. 11 or 1/z²) and
//! color. The difference from the ray casters: a voxel gets one measurement per frame (from the
//! pixel its centre projects to) instead of one per ray crossing it, so weights count frames, not
//! rays (as in Open3D); the distances agree within a bound the tests state.
//!
//! Which voxels are updated follows [`FreeSpace`]: `Band` — voxels with `sdf < τ` in the blocks
//! allocated by this frame's bands; `AllocatedBlocks` — also free space (`sdf ≥ τ`) in every
//! block that existed before the frame and lies in the view frustum; `Carve` — also the blocks
//! crossed by rays from the camera (cast at every [`CARVE_STRIDE`]-th pixel in x and y, block by
//! block), all voxels.
//!
//! Deterministic: the block list is sorted, each block is written by one task from read-only
//! frame data, so the volume is byte-identical for any thread count.
//!
//! Speed: a block's 512 voxels are projected, looked up in the depth image (padded so that the
//! lookup has no branch), tested and given their distance in flat loops that compile to SIMD on
//! the baseline targets (SSE2 on x86-64, NEON on aarch64; no target-cpu flags), and on x86-64
//! CPUs with AVX2 (detected at run time) to 8-lane AVX2 as well, with the same result to the bit;
//! a row of 8 voxels with a measurement is then fused at once.
//! Pinhole rays are computed, not read from a table; the band allocation handles 8 sampled
//! pixels at once. BENCHMARKS.md has the figures against Open3D.

use chiro_types::{ImageView, PinholeCamera, ProbabilityView, Rgb8};
use rayon::prelude::*;

use crate::frame::DepthFrame;
use crate::integrate::{
    GRAY, IntegrationStats, KIND_DYNAMIC, KIND_INVALID, KIND_SKY, KIND_STATIC, Semantics, block_key, block_of_key,
    check_semantics, floor_i32, floor_in_range, in_voxel_range, traverse, traverse_floored,
};
use crate::layer::{Block, Layer, VOXELS_PER_BLOCK};
use crate::map::VolumetricMap;
use crate::rays::RayCache;
use crate::semantic::{SemanticBlock, SemanticLayer, log_likelihood_units};
use crate::voxel::{FusableVoxel, RowMeasurements};
use crate::{BlockIndex, FreeSpace, TsdfConfig, TsdfError, VOXELS_PER_SIDE, WeightMode};

/// With [`FreeSpace::Carve`], a free-space ray (block by block) is cast from the camera at every
/// this many pixels in x and y (of those the allocation stride visits). At 585 px focal length and 4 m this is a 2.7 cm spacing against
/// 16 cm blocks (2 cm voxels), so only block corners grazed by the gaps can be missed.
pub const CARVE_STRIDE: usize = 4;

/// Default pixel stride of block allocation, in x and y: what Open3D's VoxelBlockGrid uses
/// (`down_factor` 4 in `GetUniqueBlockCoordinates`). At 585 px focal length a 4-pixel step is
/// 2.7 cm at 4 m against a 16 cm block (2 cm voxels) and a 16 cm band, so a block is missed only
/// where the bands of the sampled pixels all pass beside it while an unsampled pixel's band grazes
/// its corner; the tests bound what this loses against the every-pixel reference.
pub const DEFAULT_ALLOCATION_STRIDE: usize = 4;

/// Largest value [`floor_small`] takes (2²²).
const SMALL_MAX: f32 = 4_194_304.0;

/// `⌊x⌋` for `x` in `[0, 2²²)`, by the 2²³ magic number (adding it rounds to an integer).
/// Unlike `x as i32`, whose saturation the baseline x86-64 target has no vector instruction for,
/// this compiles to SIMD (add, compare, integer subtract).
#[inline(always)]
fn floor_small(x: f32) -> i32 {
    const MAGIC: f32 = 8_388_608.0;
    let t = x + MAGIC;
    let rounded = t - MAGIC;
    (t.to_bits() as i32 - MAGIC.to_bits() as i32) - i32::from(rounded > x)
}

/// Each voxel's local coordinates (x, y, z in 0..8) as floats, in the block's linear order: read
/// by the projection loop rather than converted from the index there.
static LOCAL_COORDS: [[f32; VOXELS_PER_BLOCK]; 3] = local_coords();

const fn local_coords() -> [[f32; VOXELS_PER_BLOCK]; 3] {
    let mut c = [[0f32; VOXELS_PER_BLOCK]; 3];
    let mut j = 0;
    while j < VOXELS_PER_BLOCK {
        c[0][j] = (j % VOXELS_PER_SIDE) as f32;
        c[1][j] = ((j / VOXELS_PER_SIDE) % VOXELS_PER_SIDE) as f32;
        c[2][j] = (j / (VOXELS_PER_SIDE * VOXELS_PER_SIDE)) as f32;
        j += 1;
    }
    c
}

/// Per-frame constants every block task reads.
struct Ctx<'a> {
    /// Depth of the usable pixels of the kind being integrated, 0 elsewhere: the one per-pixel
    /// array every voxel reads (1.2 MB at 640×480), row-major, followed by one padding 0 that a
    /// voxel off the image reads (so the lookup needs no branch).
    zbuf: &'a [f32],
    /// Class per pixel (with semantics only; empty otherwise).
    labels: &'a [u8],
    color: Option<ImageView<'a, Rgb8>>,
    inverse_square: bool,
    /// The camera's ray table ([`RayCache`]); empty for a pinhole camera, whose rays are computed.
    rays: &'a [[f32; 4]],
    camera: &'a PinholeCamera,
    width: usize,
    height: usize,
    pinhole: bool,
    /// camera_from_world rotation, row-major.
    rot_cw: [[f32; 3]; 3],
    origin_w: [f64; 3],
    voxel_size_m: f64,
    tau: f32,
    vs: f32,
    dropoff: bool,
    max_weight: f32,
    semantic_band_m: f32,
    stamp_ns: i64,
    sem: Option<&'a Semantics<'a>>,
    /// Quantised log-likelihoods per probability pixel (classes each).
    ll: &'a [i16],
    classes: usize,
}

impl Ctx<'_> {
    /// The pixel a camera-frame point lands on (nearest pixel centre).
    #[inline]
    fn pixel(&self, pc: [f32; 3]) -> Option<(usize, usize)> {
        if pc[2] <= 1e-6 {
            return None;
        }
        let (u, v) = if self.pinhole {
            let inv = 1.0 / pc[2];
            let c = self.camera;
            (c.fx as f32 * pc[0] * inv + c.cx as f32, c.fy as f32 * pc[1] * inv + c.cy as f32)
        } else {
            let q =
                self.camera.project(&nalgebra::Point3::new(f64::from(pc[0]), f64::from(pc[1]), f64::from(pc[2])))?;
            (q.x as f32, q.y as f32)
        };
        // Nearest pixel centre; truncation is floor for the non-negative values that pass.
        let (ui, vi) = (u + 0.5, v + 0.5);
        if !(ui >= 0.0 && vi >= 0.0 && ui < self.width as f32 && vi < self.height as f32) {
            return None;
        }
        Some((ui as usize, vi as usize))
    }

    /// Voxel (0, 0, 0)'s centre of a block and the per-voxel steps, camera frame.
    fn block_frame(&self, index: BlockIndex) -> ([f32; 3], [[f32; 3]; 3]) {
        let vs = self.voxel_size_m;
        let side = VOXELS_PER_SIDE as f64;
        let c = [
            (f64::from(index.x) * side + 0.5) * vs - self.origin_w[0],
            (f64::from(index.y) * side + 0.5) * vs - self.origin_w[1],
            (f64::from(index.z) * side + 0.5) * vs - self.origin_w[2],
        ];
        let c = [c[0] as f32, c[1] as f32, c[2] as f32];
        let r = &self.rot_cw;
        let base = [
            r[0][0] * c[0] + r[0][1] * c[1] + r[0][2] * c[2],
            r[1][0] * c[0] + r[1][1] * c[1] + r[1][2] * c[2],
            r[2][0] * c[0] + r[2][1] * c[1] + r[2][2] * c[2],
        ];
        let s = self.vs;
        let steps = [
            [r[0][0] * s, r[1][0] * s, r[2][0] * s],
            [r[0][1] * s, r[1][1] * s, r[2][1] * s],
            [r[0][2] * s, r[1][2] * s, r[2][2] * s],
        ];
        (base, steps)
    }

    /// Fuses the frame into one block's voxels; returns the voxels updated.
    ///
    /// Two stages: the projection, the depth lookup, the depth test and the distance of all the
    /// block's voxels in flat loops (SIMD on the baseline targets, SSE2 and NEON), then the rows
    /// of [`VOXELS_PER_SIDE`] voxels (along the block's x) with a voxel that passed, each fused at
    /// once ([`FusableVoxel::fuse_row`]).
    ///
    /// On x86-64 CPUs with AVX2 (detected at run time) the same code runs compiled for AVX2
    /// (8 lanes instead of 4). The arithmetic is the same IEEE operations in the same order (no
    /// FMA contraction), so the volume is byte-identical with and without it.
    #[inline(never)]
    fn integrate_block<V: FusableVoxel>(
        &self,
        index: BlockIndex,
        voxels: &mut [V; VOXELS_PER_BLOCK],
        semantic: Option<&mut Option<SemanticBlock>>,
        kind: u8,
        free_here: bool,
    ) -> usize {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { self.integrate_block_avx2(index, voxels, semantic, kind, free_here) };
        }
        self.integrate_block_lanes(index, voxels, semantic, kind, free_here)
    }

    /// [`Self::integrate_block_lanes`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn integrate_block_avx2<V: FusableVoxel>(
        &self,
        index: BlockIndex,
        voxels: &mut [V; VOXELS_PER_BLOCK],
        semantic: Option<&mut Option<SemanticBlock>>,
        kind: u8,
        free_here: bool,
    ) -> usize {
        self.integrate_block_lanes(index, voxels, semantic, kind, free_here)
    }

    /// The body of [`Self::integrate_block`], inlined into each instruction-set variant.
    #[inline(always)]
    fn integrate_block_lanes<V: FusableVoxel>(
        &self,
        index: BlockIndex,
        voxels: &mut [V; VOXELS_PER_BLOCK],
        mut semantic: Option<&mut Option<SemanticBlock>>,
        kind: u8,
        free_here: bool,
    ) -> usize {
        const L: usize = VOXELS_PER_SIDE;
        let (base, [ex, ey, ez]) = self.block_frame(index);
        let tau = self.tau;
        let free_limit_m = tau * (1.0 - 1e-4);
        let with_semantics = self.classes > 0 && kind == KIND_STATIC;
        let reject_m = tau + self.vs;
        let cam = self.camera;
        let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
        let (inv_fx, inv_fy) = ((1.0 / cam.fx) as f32, (1.0 / cam.fy) as f32);
        // floor_small needs coordinates under 2²²: wider images are cut there (no camera has them).
        let (w_f, h_f) = ((self.width as f32).min(SMALL_MAX), (self.height as f32).min(SMALL_MAX));
        let width = i32::try_from(self.width).unwrap_or(i32::MAX);
        // The padding element after the image's pixels: its lookup reads "no depth".
        let Some(last) = self.zbuf.len().checked_sub(1) else { return 0 };
        let outside = u32::try_from(last).unwrap_or(u32::MAX);
        // Stage 1, the whole block in one flat loop (which the compiler vectorizes cleanly): each
        // voxel centre in the camera frame, its nearest pixel (`outside` where it is behind the
        // camera or off the image) and that pixel's depth where the voxel passes the cheap test
        // below (0 elsewhere).
        const N: usize = VOXELS_PER_BLOCK;
        let mut px = [0f32; N];
        let mut py = [0f32; N];
        let mut pz = [0f32; N];
        let mut ui = [0u32; N];
        let mut vi = [0u32; N];
        let mut pix = [outside; N];
        let mut zk = [0f32; N];
        for j in 0..N {
            // The same operations in the same order as a row origin plus a lane step.
            let (fx_l, fy_row, fz_row) = (LOCAL_COORDS[0][j], LOCAL_COORDS[1][j], LOCAL_COORDS[2][j]);
            px[j] = (base[0] + fy_row * ey[0] + fz_row * ez[0]) + fx_l * ex[0];
            py[j] = (base[1] + fy_row * ey[1] + fz_row * ez[1]) + fx_l * ex[1];
            pz[j] = (base[2] + fy_row * ey[2] + fz_row * ez[2]) + fx_l * ex[2];
        }
        if self.pinhole {
            for j in 0..N {
                let inv = 1.0 / pz[j];
                let u = fx * px[j] * inv + cx + 0.5;
                let v = fy * py[j] * inv + cy + 0.5;
                let ok = pz[j] > 1e-6 && u >= 0.0 && v >= 0.0 && u < w_f && v < h_f;
                let (uu, vv) = if ok { (floor_small(u), floor_small(v)) } else { (0, 0) };
                ui[j] = uu as u32;
                vi[j] = vv as u32;
                pix[j] = if ok { (vv * width + uu) as u32 } else { outside };
            }
        } else {
            for j in 0..N {
                if let Some((u, v)) = self.pixel([px[j], py[j], pz[j]]) {
                    ui[j] = u as u32;
                    vi[j] = v as u32;
                    pix[j] = u32::try_from(v * self.width + u).unwrap_or(outside);
                }
            }
        }
        // Cheap rejection by the projective distance z − p_z: the distance along the ray differs
        // from it by the factor |r| ≥ 1 and by the half-pixel offset of the centre from the
        // pixel's ray (millimetres), far inside the one-voxel margin. The buffer holds no NaN
        // (only depths within the ray limits, 0 elsewhere).
        for j in 0..N {
            // SAFETY: the index is clamped to `outside`, the buffer's last element.
            let z = unsafe { *self.zbuf.get_unchecked(pix[j].min(outside) as usize) };
            let dz = z - pz[j];
            let k = z > 0.0 && dz >= -reject_m && (free_here || dz <= reject_m);
            zk[j] = if k { z } else { 0.0 };
        }
        let mut sdf_all = [0f32; N];
        if self.pinhole {
            for j in 0..N {
                let rx = (ui[j] as f32 - cx) * inv_fx;
                let ry = (vi[j] as f32 - cy) * inv_fy;
                let n = (rx * rx + ry * ry + 1.0).sqrt();
                let inv_n = 1.0 / n;
                sdf_all[j] = zk[j] * n - (px[j] * (rx * inv_n) + py[j] * (ry * inv_n) + pz[j] * inv_n);
            }
        }
        // Stage 2, a row of L voxels (along the block's x) at a time: the rows with a voxel that
        // passed are fused.
        let mut updated = 0;
        for row in 0..L * L {
            let at = row * L;
            let (Some(zm), Some(px), Some(py), Some(pz), Some(ui), Some(vi), Some(pix)) = (
                lanes::<f32>(&zk, at),
                lanes::<f32>(&px, at),
                lanes::<f32>(&py, at),
                lanes::<f32>(&pz, at),
                lanes::<u32>(&ui, at),
                lanes::<u32>(&vi, at),
                lanes::<u32>(&pix, at),
            ) else {
                continue;
            };
            let mut keep = 0u32;
            for (i, z) in zm.iter().enumerate() {
                keep |= u32::from(*z > 0.0) << i;
            }
            if keep == 0 {
                continue;
            }
            // Distance along the pixel's ray r = ((u − cx)/fx, (v − cy)/fy, 1): the ray is
            // computed rather than loaded (one array less to miss in).
            let mut sdf = [0f32; L];
            if self.pinhole {
                if let Some(s) = lanes::<f32>(&sdf_all, at) {
                    sdf = *s;
                }
            } else {
                for i in 0..L {
                    if keep & (1 << i) != 0 {
                        let r = self.rays.get(pix[i] as usize).copied().unwrap_or([f32::NAN; 4]);
                        let inv_n = 1.0 / r[3];
                        sdf[i] = zm[i] * r[3] - (px[i] * r[0] + py[i] * r[1] + pz[i] * r[2]) * inv_n;
                    }
                }
            }
            // The pixel's weight (Eq. 11 or 1/z²) with voxblox's drop-off behind the surface, and
            // the lanes that take a measurement: within [−τ, τ) (or free space where it is
            // fused), with a positive weight; NaN fails every test.
            let weight: [f32; L] = std::array::from_fn(|i| {
                let mut w = if self.inverse_square { 1.0 / (zm[i] * zm[i]) } else { 1.0 };
                if self.dropoff && sdf[i] < -self.vs {
                    w *= (tau + sdf[i]) / (tau - self.vs);
                }
                w
            });
            let mut fuse = 0u32;
            let mut near = 0u32;
            for i in 0..L {
                let ok = sdf[i] >= -tau && (sdf[i] < tau || free_here) && weight[i] > 0.0;
                fuse |= u32::from(ok) << i;
                near |= u32::from(sdf[i] < tau) << i;
            }
            let fuse = fuse & keep;
            if fuse == 0 {
                continue;
            }
            let near = near & fuse;
            let mut m = RowMeasurements {
                mask: fuse,
                sdf_m: std::array::from_fn(|i| sdf[i].min(tau)),
                weight,
                color: [GRAY; L],
                near_surface: near,
                label: [0; L],
                free_limit_m,
                stamp_ns: self.stamp_ns,
            };
            // Colors are fused only near the surface: the image is read only there.
            if let Some(c) = self.color.as_ref() {
                let mut lanes = near;
                while lanes != 0 {
                    let i = lanes.trailing_zeros() as usize;
                    lanes &= lanes - 1;
                    let u = ui[i] as usize;
                    m.color[i] = c
                        .row_bytes(vi[i])
                        .and_then(|row| row.get(3 * u..3 * u + 3))
                        .map_or(GRAY, |c| [c[0], c[1], c[2]]);
                }
            }
            if !self.labels.is_empty() {
                let mut lanes = fuse;
                while lanes != 0 {
                    let i = lanes.trailing_zeros() as usize;
                    lanes &= lanes - 1;
                    m.label[i] = self.labels.get(pix[i] as usize).copied().unwrap_or(0);
                }
            }
            let Some(row_voxels) = voxels.get_mut(row * L..row * L + L).and_then(|r| <&mut [V; L]>::try_from(r).ok())
            else {
                continue;
            };
            V::fuse_row(row_voxels, &m, self.max_weight);
            updated += fuse.count_ones() as usize;
            if let (true, Some(sem), Some(slot)) = (with_semantics, self.sem, semantic.as_deref_mut()) {
                let mut lanes = fuse;
                while lanes != 0 {
                    let i = lanes.trailing_zeros() as usize;
                    lanes &= lanes - 1;
                    if m.sdf_m[i].abs() > self.semantic_band_m {
                        continue;
                    }
                    let (qx, qy) = sem.pixel(ui[i], vi[i], self.width as u32, self.height as u32);
                    let at = (qy as usize * sem.probs.width() as usize + qx as usize) * self.classes;
                    if let Some(l) = self.ll.get(at..at + self.classes) {
                        slot.get_or_insert_with(|| SemanticBlock::new(self.classes)).fuse(row * L + i, l);
                    }
                }
            }
        }
        updated
    }
}

/// The [`VOXELS_PER_SIDE`] lanes of `all` from `at` (one row of a block).
#[inline(always)]
fn lanes<T>(all: &[T; VOXELS_PER_BLOCK], at: usize) -> Option<&[T; VOXELS_PER_SIDE]> {
    all.get(at..at + VOXELS_PER_SIDE).and_then(|r| r.try_into().ok())
}

/// A block's share of one frame.
struct Task<V> {
    index: BlockIndex,
    /// `None` until the task allocates a block that did not exist.
    block: Option<Block<V>>,
    semantic: Option<SemanticBlock>,
    existed: bool,
    updated: usize,
}

/// The projective per-block integrator (see the [module docs](self)): the fast mode, checked
/// against [`crate::ReferenceIntegrator`] by the tests.
#[derive(Debug)]
pub struct ProjectiveIntegrator {
    cfg: TsdfConfig,
    rays: RayCache,
    /// Class per pixel (with semantics).
    labels: Vec<u8>,
    /// Depth of the time-varying pixels (with semantics).
    zdyn: Vec<f32>,
    keys: Vec<u64>,
    ll: Vec<i16>,
    zbuf: Vec<f32>,
    allocation_stride: usize,
}

impl ProjectiveIntegrator {
    /// An integrator for maps built with `cfg`.
    pub fn new(cfg: TsdfConfig) -> Self {
        ProjectiveIntegrator {
            cfg,
            rays: RayCache::default(),
            labels: Vec::new(),
            zdyn: Vec::new(),
            keys: Vec::new(),
            ll: Vec::new(),
            zbuf: Vec::new(),
            allocation_stride: DEFAULT_ALLOCATION_STRIDE,
        }
    }

    /// Blocks are allocated from the bands of every `stride`-th pixel in x and y (1: every
    /// pixel, exact; default [`DEFAULT_ALLOCATION_STRIDE`]). Values below 1 count as 1.
    pub fn with_allocation_stride(mut self, stride: usize) -> Self {
        self.allocation_stride = stride.max(1);
        self
    }

    /// Fuses one frame (and, with a semantic map, its class probabilities).
    ///
    /// Called from outside the rayon pool, the whole frame runs on a pool thread: each of the
    /// frame's parallel passes then starts there, rather than handing a job to the pool and
    /// waking the caller back once per pass.
    pub fn integrate(
        &mut self,
        map: &mut VolumetricMap,
        frame: &DepthFrame,
        probabilities: Option<&ProbabilityView>,
    ) -> Result<IntegrationStats, TsdfError> {
        if rayon::current_thread_index().is_some() {
            self.integrate_here(map, frame, probabilities)
        } else {
            rayon::scope(|_| self.integrate_here(map, frame, probabilities))
        }
    }

    fn integrate_here(
        &mut self,
        map: &mut VolumetricMap,
        frame: &DepthFrame,
        probabilities: Option<&ProbabilityView>,
    ) -> Result<IntegrationStats, TsdfError> {
        frame.validate()?;
        let sem = check_semantics(map, frame, probabilities)?;
        let pinhole = frame.camera.distortion == chiro_types::Distortion::None;
        // Pinhole rays are computed where they are needed; only a distortion model needs the table.
        if !pinhole {
            self.rays.update(&frame.camera);
        }
        let counts = self.samples(frame, sem.as_ref());
        let mut stats = IntegrationStats {
            pixels_integrated: counts[usize::from(KIND_STATIC)],
            pixels_time_varying: counts[usize::from(KIND_DYNAMIC)],
            pixels_sky: counts[usize::from(KIND_SKY)],
            pixels_invalid: counts[usize::from(KIND_INVALID)],
            ..IntegrationStats::default()
        };
        let classes = sem.as_ref().map_or(0, |s| s.probs.classes());
        self.ll.clear();
        if let Some(s) = sem.as_ref() {
            let (pw, ph) = (s.probs.width() as usize, s.probs.height() as usize);
            self.ll.resize(pw * ph * classes, 0);
            self.ll.par_chunks_mut(classes * pw.max(1)).enumerate().for_each_init(Vec::new, |tmp, (py, row)| {
                for (px, dst) in row.chunks_exact_mut(classes).enumerate() {
                    log_likelihood_units(
                        (0..classes).map(|c| s.probs.get(c, px as u32, py as u32).unwrap_or(0.0)),
                        tmp,
                    );
                    dst.copy_from_slice(tmp);
                }
            });
        }
        let iso = frame.world_from_camera.isometry();
        let rm = iso.rotation.to_rotation_matrix();
        let m = rm.matrix();
        let t = iso.translation.vector;
        let mut ctx = Ctx {
            zbuf: &self.zbuf,
            labels: &self.labels,
            color: frame.color,
            inverse_square: self.cfg.weight_mode == WeightMode::InverseSquareDepth,
            rays: if pinhole { &[] } else { self.rays.rays() },
            camera: &frame.camera,
            width: frame.camera.width as usize,
            height: frame.camera.height as usize,
            pinhole,
            // camera_from_world = transpose.
            rot_cw: [
                [m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32],
                [m[(0, 1)] as f32, m[(1, 1)] as f32, m[(2, 1)] as f32],
                [m[(0, 2)] as f32, m[(1, 2)] as f32, m[(2, 2)] as f32],
            ],
            origin_w: [t.x, t.y, t.z],
            voxel_size_m: self.cfg.voxel_size_m,
            tau: self.cfg.truncation_m as f32,
            vs: self.cfg.voxel_size_m as f32,
            dropoff: self.cfg.weight_mode == WeightMode::InverseSquareDepth,
            max_weight: self.cfg.max_weight as f32,
            semantic_band_m: (self.cfg.semantic_band_voxels * self.cfg.voxel_size_m) as f32,
            stamp_ns: frame.stamp.as_nanos(),
            sem: sem.as_ref(),
            ll: &self.ll,
            classes,
        };
        let (tsdf, semantic, dynamic) = map.layers_mut();
        let semantic = if sem.is_some() { semantic } else { None };
        let free = self.cfg.free_space;
        band_blocks(&ctx, free == FreeSpace::Carve, self.allocation_stride, &self.cfg, &mut self.keys);
        let (written, voxels) = fuse_blocks(tsdf, semantic, &ctx, KIND_STATIC, free, &self.cfg, &self.keys);
        stats.blocks_touched = written;
        stats.voxels_updated = voxels;
        if stats.pixels_time_varying > 0 {
            ctx.zbuf = &self.zdyn;
            band_blocks(&ctx, false, self.allocation_stride, &self.cfg, &mut self.keys);
            let (_, v) = fuse_blocks(dynamic, None, &ctx, KIND_DYNAMIC, FreeSpace::Band, &self.cfg, &self.keys);
            stats.voxels_updated += v;
        } else {
            dynamic.next_generation();
        }
        map.expire_dynamic(frame.stamp);
        Ok(stats)
    }

    /// The static pixels' depths ([`Ctx::zbuf`]) and, with semantics, each pixel's class and
    /// the time-varying pixels' depths (rows in parallel, one pass); returns the pixel count per
    /// kind.
    fn samples(&mut self, frame: &DepthFrame, sem: Option<&Semantics>) -> [usize; 4] {
        let (w, h) = (frame.camera.width, frame.camera.height);
        let (min_z, max_z) = (self.cfg.min_ray_length_m as f32, self.cfg.max_ray_length_m as f32);
        let n = w as usize * h as usize;
        let row_len = w.max(1) as usize;
        // Every pixel is written below: resizing keeps last frame's buffers without clearing. The
        // depth buffers end in one padding 0 (see [`Ctx::zbuf`]), outside the rows written.
        self.zbuf.resize(n + 1, 0.0);
        let m = if sem.is_some() { n } else { 0 };
        self.labels.resize(m, 0);
        self.zdyn.resize(m + 1, 0.0);
        for pad in [self.zbuf.last_mut(), self.zdyn.last_mut()].into_iter().flatten() {
            *pad = 0.0;
        }
        let check_rays = frame.camera.distortion != chiro_types::Distortion::None && !self.rays.all_finite();
        let per_row = |labels: &mut [u8], zdyn: &mut [f32], zrow: &mut [f32], y: usize| {
            let y = y as u32;
            let ray_row = check_rays.then(|| self.rays.row(y as usize, w as usize));
            let valid = frame.depth.row_into(y, min_z, max_z, ray_row, zrow);
            let mut counts = [0usize; 4];
            counts[usize::from(KIND_INVALID)] = zrow.len() - valid;
            counts[usize::from(KIND_STATIC)] = valid;
            let Some(s) = sem else { return counts };
            // Time-varying pixels move to their own buffer, sky pixels are dropped.
            zdyn.fill(0.0);
            for (x, (zb, (label, zd))) in zrow.iter_mut().zip(labels.iter_mut().zip(zdyn.iter_mut())).enumerate() {
                if *zb <= 0.0 {
                    continue;
                }
                let (px, py) = s.pixel(x as u32, y, w, h);
                let Some((l, _)) = s.probs.argmax(px, py) else { continue };
                *label = l.0;
                match s.roles.get(usize::from(l.0)).copied().flatten() {
                    Some(role) if role.is_time_varying() => {
                        *zd = *zb;
                        *zb = 0.0;
                        counts[usize::from(KIND_DYNAMIC)] += 1;
                        counts[usize::from(KIND_STATIC)] -= 1;
                    }
                    Some(chiro_types::Role::Sky) => {
                        *zb = 0.0;
                        counts[usize::from(KIND_SKY)] += 1;
                        counts[usize::from(KIND_STATIC)] -= 1;
                    }
                    _ => {}
                }
            }
            counts
        };
        let sum = |a: [usize; 4], b: [usize; 4]| [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]];
        if sem.is_some() {
            self.zbuf[..n]
                .par_chunks_mut(row_len)
                .zip(self.labels.par_chunks_mut(row_len))
                .zip(self.zdyn[..n].par_chunks_mut(row_len))
                .enumerate()
                .map(|(y, ((zrow, labels), zdyn))| {
                    labels.fill(0);
                    per_row(labels, zdyn, zrow, y)
                })
                .reduce(|| [0usize; 4], sum)
        } else {
            self.zbuf[..n]
                .par_chunks_mut(row_len)
                .enumerate()
                .map(|(y, zrow)| per_row(&mut [], &mut [], zrow, y))
                .reduce(|| [0usize; 4], sum)
        }
    }
}

/// The blocks crossed by the truncation bands `[p − τd, p + τd]` of every `stride`-th pixel (in x
/// and y) with a depth in [`Ctx::zbuf`] (and,
/// with `carve`, by the rays from the camera at every [`CARVE_STRIDE`]-th pixel), as sorted,
/// deduplicated block keys. Rows in parallel; the result does not depend on the thread count.
fn band_blocks(ctx: &Ctx, carve: bool, stride: usize, cfg: &TsdfConfig, out: &mut Vec<u64>) {
    let inv_block = (1.0 / cfg.block_size_m()) as f32;
    let o = [ctx.origin_w[0] as f32, ctx.origin_w[1] as f32, ctx.origin_w[2] as f32];
    let r = &ctx.rot_cw;
    let tau = ctx.tau;
    let w = ctx.width.max(1);
    let cam = ctx.camera;
    let (cx, cy) = (cam.cx as f32, cam.cy as f32);
    let (inv_fx, inv_fy) = ((1.0 / cam.fx) as f32, (1.0 / cam.fy) as f32);
    let h = ctx.height;
    let rows: Vec<Vec<u64>> = (0..h)
        .into_par_iter()
        .step_by(stride)
        .map(|y| {
            let depths = ctx.zbuf.get(y * w..(y + 1) * w).unwrap_or(&[]);
            let rays = ctx.rays.get(y * w..(y + 1) * w).unwrap_or(&[]);
            let mut keys = Vec::new();
            // The last few keys pushed: neighbouring pixels cross the same one to three blocks.
            let mut recent = [u64::MAX; 4];
            let mut slot = 0usize;
            let mut push = |v: [i32; 3], keys: &mut Vec<u64>| {
                let k = block_key(BlockIndex::new(v[0], v[1], v[2]));
                if !recent.contains(&k) {
                    recent[slot % 4] = k;
                    slot += 1;
                    keys.push(k);
                }
            };
            let ry = (y as f32 - cy) * inv_fy;
            // Sampled pixels in chunks of C lanes: the rays and band ends are computed for a
            // chunk at once (SIMD), the block walk per pixel.
            const C: usize = 8;
            let stride_f = stride as f32;
            let carve_row = carve && y.is_multiple_of(CARVE_STRIDE);
            let mut x0 = 0usize;
            while x0 < w {
                let xs: [usize; C] = std::array::from_fn(|j| x0 + j * stride);
                x0 += C * stride;
                let z: [f32; C] = std::array::from_fn(|j| depths.get(xs[j]).copied().unwrap_or(0.0));
                if !z.iter().any(|&z| z > 0.0) {
                    continue;
                }
                // The pinhole ray is computed rather than loaded: the table is 4.9 MB at 640×480
                // and this loop otherwise waits on it.
                let ray: [[f32; 4]; C] = if ctx.pinhole {
                    std::array::from_fn(|j| {
                        let rx = ((xs[0] as f32 + j as f32 * stride_f) - cx) * inv_fx;
                        [rx, ry, 1.0, (rx * rx + ry * ry + 1.0).sqrt()]
                    })
                } else {
                    std::array::from_fn(|j| rays.get(xs[j]).copied().unwrap_or([f32::NAN; 4]))
                };
                let mut a = [[0f32; 3]; C];
                let mut b = [[0f32; 3]; C];
                for j in 0..C {
                    let ray = ray[j];
                    // Unit world direction: camera_from_world transposed.
                    let inv_n = 1.0 / ray[3];
                    let e = [ray[0] * inv_n, ray[1] * inv_n, ray[2] * inv_n];
                    let d = [
                        r[0][0] * e[0] + r[1][0] * e[1] + r[2][0] * e[2],
                        r[0][1] * e[0] + r[1][1] * e[1] + r[2][1] * e[2],
                        r[0][2] * e[0] + r[1][2] * e[1] + r[2][2] * e[2],
                    ];
                    let len = z[j] * ray[3];
                    let back = if carve_row && xs[j].is_multiple_of(CARVE_STRIDE) { len } else { tau.min(len) };
                    a[j] = [
                        (o[0] + d[0] * (len - back)) * inv_block,
                        (o[1] + d[1] * (len - back)) * inv_block,
                        (o[2] + d[2] * (len - back)) * inv_block,
                    ];
                    b[j] = [
                        (o[0] + d[0] * (len + tau)) * inv_block,
                        (o[1] + d[1] * (len + tau)) * inv_block,
                        (o[2] + d[2] * (len + tau)) * inv_block,
                    ];
                }
                // The band ends' blocks for the chunk at once (SIMD) where they are in range; a
                // lane out of range (or NaN) takes the checked path below.
                let in_range: [bool; C] = std::array::from_fn(|j| in_voxel_range(a[j]) && in_voxel_range(b[j]));
                let fa: [[i32; 3]; C] =
                    std::array::from_fn(|j| a[j].map(|c| floor_in_range(if in_range[j] { c } else { 0.0 })));
                let fb: [[i32; 3]; C] =
                    std::array::from_fn(|j| b[j].map(|c| floor_in_range(if in_range[j] { c } else { 0.0 })));
                for j in 0..C {
                    // Depths are 0 where there is none (and past the row's end), never NaN.
                    if z[j] <= 0.0 {
                        continue;
                    }
                    let (a, b) = (a[j], b[j]);
                    if in_range[j] {
                        if fa[j] == fb[j] {
                            push(fa[j], &mut keys);
                        } else {
                            traverse_floored(a, b, fa[j], fb[j], |v| push(v, &mut keys));
                        }
                        continue;
                    }
                    let (fa, fb) = (a.map(floor_i32), b.map(floor_i32));
                    if fa == fb && a.iter().all(|c| c.abs() < 1.0e8) {
                        push(fa, &mut keys);
                    } else {
                        traverse(a, b, |v| push(v, &mut keys));
                    }
                }
            }
            // Neighbouring pixels share blocks: deduplicate per row before the global sort.
            keys.sort_unstable();
            keys.dedup();
            keys
        })
        .collect();
    out.clear();
    for r in rows {
        out.extend_from_slice(&r);
    }
    sort_dedup(out);
}

/// Below this many keys a sort runs on the calling thread: a parallel sort of a frame's few
/// thousand keys costs more in waking and joining the pool than it saves.
const PARALLEL_SORT_MIN: usize = 1 << 16;

/// Below this many allocated blocks the frustum test runs on the calling thread (same reason).
const PARALLEL_FRUSTUM_MIN: usize = 1 << 14;

/// Sorts and deduplicates block keys (the result does not depend on how).
fn sort_dedup(keys: &mut Vec<u64>) {
    if keys.len() < PARALLEL_SORT_MIN {
        keys.sort_unstable();
    } else {
        keys.par_sort_unstable();
    }
    keys.dedup();
}

/// `true` when a block may be seen by the camera (its bounding sphere meets the frustum within
/// the depth range).
fn in_frustum(ctx: &Ctx, index: BlockIndex, max_depth_m: f32) -> bool {
    let (base, [ex, ey, ez]) = ctx.block_frame(index);
    let h = 3.5;
    let c = [
        base[0] + h * (ex[0] + ey[0] + ez[0]),
        base[1] + h * (ex[1] + ey[1] + ez[1]),
        base[2] + h * (ex[2] + ey[2] + ez[2]),
    ];
    let radius = ctx.vs * VOXELS_PER_SIDE as f32 * 0.87;
    if c[2] < -radius || c[2] > max_depth_m + ctx.tau + radius {
        return false;
    }
    if !ctx.pinhole || c[2] <= radius * 1.01 {
        return true;
    }
    let cam = ctx.camera;
    let (fx, fy) = (cam.fx as f32, cam.fy as f32);
    let depth = c[2] - radius;
    let (u, v) = (fx * c[0] / c[2] + cam.cx as f32, fy * c[1] / c[2] + cam.cy as f32);
    let (mu, mv) = (fx * radius / depth + 1.0, fy * radius / depth + 1.0);
    u >= -mu && u <= ctx.width as f32 + mu && v >= -mv && v <= ctx.height as f32 + mv
}

/// Updates the blocks of one layer, one task per block; returns (blocks written, voxels updated).
fn fuse_blocks<V: FusableVoxel>(
    layer: &mut Layer<V>,
    mut semantic: Option<&mut SemanticLayer>,
    ctx: &Ctx,
    kind: u8,
    free: FreeSpace,
    cfg: &TsdfConfig,
    band: &[u64],
) -> (usize, usize) {
    let generation = layer.next_generation();
    let mut keys: Vec<u64> = band.to_vec();
    if free != FreeSpace::Band {
        let max_depth = cfg.max_ray_length_m as f32;
        // Every allocated block is tested: in parallel, as the map grows with the scene.
        if layer.block_count() < PARALLEL_FRUSTUM_MIN {
            keys.extend(layer.keys().filter(|&k| in_frustum(ctx, k, max_depth)).map(block_key));
        } else {
            let existing: Vec<BlockIndex> = layer.keys().collect();
            let seen: Vec<u64> =
                existing.par_iter().filter(|&&k| in_frustum(ctx, k, max_depth)).map(|&k| block_key(k)).collect();
            keys.extend_from_slice(&seen);
        }
        sort_dedup(&mut keys);
    }
    let mut tasks: Vec<Task<V>> = keys
        .iter()
        .map(|&k| {
            let index = block_of_key(k);
            // New blocks are allocated by their task, in parallel (zeroing, page faults).
            let block = layer.take_block(index);
            let existed = block.is_some();
            let sem_block = semantic.as_deref_mut().and_then(|s| s.take_block(index));
            Task { index, block, semantic: sem_block, existed, updated: 0 }
        })
        .collect();
    let with_semantics = semantic.is_some();
    tasks.par_iter_mut().for_each(|task| {
        let free_here = match free {
            FreeSpace::Band => false,
            FreeSpace::AllocatedBlocks => task.existed,
            FreeSpace::Carve => true,
        };
        let sem_slot = if with_semantics { Some(&mut task.semantic) } else { None };
        let block = task.block.get_or_insert_with(|| Block::new(generation));
        task.updated = ctx.integrate_block(task.index, block.voxels_mut(), sem_slot, kind, free_here);
        if task.updated > 0 {
            block.touch(generation);
        }
    });
    let (mut written, mut voxels) = (0, 0);
    for task in tasks {
        written += usize::from(task.updated > 0);
        voxels += task.updated;
        if let (true, Some(block)) = (task.updated > 0 || task.existed, task.block) {
            layer.put_block(task.index, block);
        }
        if let (Some(s), Some(sb)) = (semantic.as_deref_mut(), task.semantic) {
            s.put_block(task.index, sb);
        }
    }
    (written, voxels)
}

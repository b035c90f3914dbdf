//! Incremental marching cubes and PLY export.
//!
//! The triangle table is generated once, at first use, from the cube's topology instead of being
//! typed in: on each face the sign changes are joined by segments (an ambiguous face, with its
//! inside corners diagonal, keeps the inside corners apart), the segments are chained into loops
//! and each loop is fanned into triangles wound so that their normals point to positive distance
//! (free space, towards the camera). Every face is decided from its own four corners only, so
//! neighbouring cubes agree and the surface is closed across cubes and blocks.
//!
//! A cube is the eight voxel centres `v + {0,1}³`; block `B` meshes the cubes whose lowest
//! corner lies in `B`, reading the blocks at +x, +y, +z for the upper corners. A cube is meshed
//! only when all eight corners have weight ≥ the mesher's minimum.

use std::collections::BTreeMap;
use std::io::Write;
use std::sync::OnceLock;

use chiro_types::Label;
use rayon::prelude::*;

use crate::layer::{Block, Layer, NEGATIVE_NEIGHBOURS, linear};
use crate::semantic::SemanticLayer;
use crate::voxel::SdfVoxel;
use crate::{BlockIndex, GlobalVoxelIndex, TsdfError, VOXELS_PER_SIDE};

/// Corner `i` of a cube is at offset `(i & 1, (i >> 1) & 1, (i >> 2) & 1)`.
const fn corner_offset(i: usize) -> [usize; 3] {
    [i & 1, (i >> 1) & 1, (i >> 2) & 1]
}

/// The 12 edges as (lower corner, upper corner): 4 along x, 4 along y, 4 along z.
const EDGES: [(usize, usize); 12] =
    [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)];

/// The axis of edge `e`.
const fn edge_axis(e: usize) -> usize {
    e / 4
}

/// The six faces, each as four corners in cyclic order.
const FACES: [[usize; 4]; 6] = [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]];

fn edge_of(a: usize, b: usize) -> Option<usize> {
    EDGES.iter().position(|&(p, q)| (p, q) == (a.min(b), a.max(b)))
}

/// Triangles (as edge triples) for each of the 256 inside/outside patterns (bit i: corner i has
/// negative distance).
fn triangle_table() -> &'static [Vec<[u8; 3]>; 256] {
    static TABLE: OnceLock<[Vec<[u8; 3]>; 256]> = OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(triangulate_case))
}

fn triangulate_case(case: usize) -> Vec<[u8; 3]> {
    let inside = |c: usize| case & (1 << c) != 0;
    // Segments between crossed edges, per face.
    let mut links: [Vec<usize>; 12] = Default::default();
    for face in FACES {
        let crossed: Vec<(usize, usize)> =
            (0..4).filter(|&k| inside(face[k]) != inside(face[(k + 1) % 4])).map(|k| (k, (k + 1) % 4)).collect();
        let mut segs: Vec<(usize, usize)> = Vec::new();
        let e = |(a, b): (usize, usize)| edge_of(face[a], face[b]);
        match crossed.len() {
            2 => segs.extend(e(crossed[0]).zip(e(crossed[1]))),
            4 => {
                // Ambiguous: cut off each inside corner on its own.
                for k in (0..4).filter(|&k| inside(face[k])) {
                    segs.extend(e(((k + 3) % 4, k)).zip(e((k, (k + 1) % 4))));
                }
            }
            _ => {}
        }
        for (a, b) in segs {
            links[a].push(b);
            links[b].push(a);
        }
    }
    let mid = |e: usize| {
        let (a, b) = EDGES[e];
        let (pa, pb) = (corner_offset(a), corner_offset(b));
        [0, 1, 2].map(|i| (pa[i] + pb[i]) as f32 / 2.0)
    };
    let mut used = [false; 12];
    let mut tris = Vec::new();
    for start in 0..12 {
        if used[start] || links[start].is_empty() {
            continue;
        }
        let mut lp = vec![start];
        used[start] = true;
        let mut prev = start;
        let mut cur = links[start][0];
        while cur != start && !used[cur] {
            used[cur] = true;
            lp.push(cur);
            let next = links[cur].iter().copied().find(|&n| n != prev).unwrap_or(start);
            prev = cur;
            cur = next;
        }
        // Orientation: the loop's normal must point from the inside corners to the outside ones.
        let mut n = [0.0f32; 3];
        for i in 0..lp.len() {
            let (p, q) = (mid(lp[i]), mid(lp[(i + 1) % lp.len()]));
            n[0] += (p[1] - q[1]) * (p[2] + q[2]);
            n[1] += (p[2] - q[2]) * (p[0] + q[0]);
            n[2] += (p[0] - q[0]) * (p[1] + q[1]);
        }
        let mut outward = [0.0f32; 3];
        for &e in &lp {
            let (a, b) = EDGES[e];
            let (pin, pout) = if inside(a) { (a, b) } else { (b, a) };
            let (ci, co) = (corner_offset(pin), corner_offset(pout));
            for i in 0..3 {
                outward[i] += co[i] as f32 - ci[i] as f32;
            }
        }
        if n[0] * outward[0] + n[1] * outward[1] + n[2] * outward[2] < 0.0 {
            lp.reverse();
        }
        for i in 1..lp.len().saturating_sub(1) {
            tris.push([lp[0] as u8, lp[i] as u8, lp[i + 1] as u8]);
        }
    }
    tris
}

/// The mesh of one block (or, from [`Mesher::combined`], of the whole map): positions in metres,
/// per-vertex color and label, triangles wound counter-clockwise seen from free space.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BlockMesh {
    /// Vertex positions, m.
    pub positions: Vec<[f32; 3]>,
    /// Vertex colors.
    pub colors: Vec<[u8; 3]>,
    /// Vertex labels (the most probable class of the nearer voxel), `None` where unknown.
    pub labels: Vec<Option<Label>>,
    /// Triangles as vertex indices.
    pub triangles: Vec<[u32; 3]>,
    /// Per vertex: the cube edge it lies on (lower voxel, axis), to weld across blocks.
    edges: Vec<(GlobalVoxelIndex, u8)>,
}

impl BlockMesh {
    /// `true` without triangles.
    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }
}

/// Incremental marching cubes: [`Mesher::update`] re-meshes only the blocks changed since its last
/// call (and their neighbours below, whose cubes read them), keeping one [`BlockMesh`] per block.
/// Use one mesher per layer.
#[derive(Debug, Clone)]
pub struct Mesher {
    meshes: BTreeMap<BlockIndex, BlockMesh>,
    last_generation: Option<u64>,
    min_weight: f32,
}

impl Default for Mesher {
    fn default() -> Self {
        Self::new(1e-4)
    }
}

impl Mesher {
    /// A mesher that skips cubes with a corner weight below `min_weight`.
    pub fn new(min_weight: f32) -> Self {
        Mesher { meshes: BTreeMap::new(), last_generation: None, min_weight }
    }

    /// Re-meshes what changed in `layer`; labels come from `semantic` when given, else from the
    /// voxels themselves ([`SdfVoxel::label`]). Returns the blocks whose mesh was rebuilt or
    /// removed, sorted.
    pub fn update<V: SdfVoxel>(&mut self, layer: &Layer<V>, semantic: Option<&SemanticLayer>) -> Vec<BlockIndex> {
        let changed = match self.last_generation {
            Some(g) => layer.changed_since(g),
            None => layer.sorted_indices(),
        };
        self.last_generation = Some(layer.generation());
        let mut dirty: Vec<BlockIndex> = changed.clone();
        for c in &changed {
            for (dx, dy, dz) in NEGATIVE_NEIGHBOURS {
                dirty.push(c.offset(dx, dy, dz));
            }
        }
        // Blocks that disappeared from the layer lose their mesh.
        dirty.extend(self.meshes.keys().filter(|k| layer.block(**k).is_none()).copied());
        dirty.sort_unstable();
        dirty.dedup();
        let min_weight = self.min_weight;
        let rebuilt: Vec<(BlockIndex, Option<BlockMesh>)> = dirty
            .par_iter()
            .map(|&k| (k, layer.block(k).map(|b| mesh_block(layer, semantic, k, b, min_weight))))
            .collect();
        for (k, m) in rebuilt {
            match m {
                Some(m) if !m.is_empty() => {
                    self.meshes.insert(k, m);
                }
                _ => {
                    self.meshes.remove(&k);
                }
            }
        }
        dirty
    }

    /// The meshes by block, sorted.
    pub fn meshes(&self) -> &BTreeMap<BlockIndex, BlockMesh> {
        &self.meshes
    }

    /// The mesh of one block.
    pub fn mesh(&self, index: BlockIndex) -> Option<&BlockMesh> {
        self.meshes.get(&index)
    }

    /// Triangles over all blocks.
    pub fn triangle_count(&self) -> usize {
        self.meshes.values().map(|m| m.triangles.len()).sum()
    }

    /// One mesh of all blocks, vertices on shared cube edges welded.
    pub fn combined(&self) -> BlockMesh {
        let mut out = BlockMesh::default();
        let mut seen: std::collections::HashMap<(GlobalVoxelIndex, u8), u32> = std::collections::HashMap::new();
        for m in self.meshes.values() {
            let remap: Vec<u32> = (0..m.positions.len())
                .map(|i| {
                    let key = m.edges.get(i).copied().unwrap_or((GlobalVoxelIndex::new(i32::MIN, 0, 0), 0));
                    *seen.entry(key).or_insert_with(|| {
                        out.positions.push(m.positions[i]);
                        out.colors.push(m.colors.get(i).copied().unwrap_or([128; 3]));
                        out.labels.push(m.labels.get(i).copied().flatten());
                        out.edges.push(key);
                        (out.positions.len() - 1) as u32
                    })
                })
                .collect();
            for t in &m.triangles {
                let t = t.map(|i| remap.get(i as usize).copied().unwrap_or(0));
                if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                    out.triangles.push(t);
                }
            }
        }
        out
    }
}

const GRID: usize = VOXELS_PER_SIDE + 1;

fn mesh_block<V: SdfVoxel>(
    layer: &Layer<V>,
    semantic: Option<&SemanticLayer>,
    index: BlockIndex,
    block: &Block<V>,
    min_weight: f32,
) -> BlockMesh {
    // The 9³ voxels this block's cubes read: its own and those of the blocks at +x, +y, +z.
    let neighbours: [Option<&Block<V>>; 8] = std::array::from_fn(|i| {
        let o = corner_offset(i);
        if i == 0 { Some(block) } else { layer.block(index.offset(o[0] as i32, o[1] as i32, o[2] as i32)) }
    });
    let mut sdf = [0.0f32; GRID * GRID * GRID];
    let mut ok = [false; GRID * GRID * GRID];
    let mut color = [[0u8; 3]; GRID * GRID * GRID];
    let g = |x: usize, y: usize, z: usize| x + GRID * (y + GRID * z);
    for z in 0..GRID {
        for y in 0..GRID {
            for x in 0..GRID {
                let (bx, by, bz) = (x / VOXELS_PER_SIDE, y / VOXELS_PER_SIDE, z / VOXELS_PER_SIDE);
                let Some(b) = neighbours[bx | (by << 1) | (bz << 2)] else { continue };
                let lin = linear([x % VOXELS_PER_SIDE, y % VOXELS_PER_SIDE, z % VOXELS_PER_SIDE]);
                let Some(v) = b.voxels().get(lin) else { continue };
                let i = g(x, y, z);
                sdf[i] = v.sdf_m();
                ok[i] = v.weight() >= min_weight && v.sdf_m().is_finite();
                color[i] = v.color();
            }
        }
    }
    let table = triangle_table();
    let vs = layer.voxel_size_m() as f32;
    let base = index.voxel([0, 0, 0]);
    let mut mesh = BlockMesh::default();
    // Vertex of each (grid corner, axis) edge already made in this block.
    let mut made = vec![u32::MAX; GRID * GRID * GRID * 3];
    for z in 0..VOXELS_PER_SIDE {
        for y in 0..VOXELS_PER_SIDE {
            for x in 0..VOXELS_PER_SIDE {
                let corners: [usize; 8] = std::array::from_fn(|c| {
                    let o = corner_offset(c);
                    g(x + o[0], y + o[1], z + o[2])
                });
                if corners.iter().any(|&c| !ok[c]) {
                    continue;
                }
                let case =
                    corners.iter().enumerate().fold(0usize, |acc, (i, &c)| acc | (usize::from(sdf[c] < 0.0) << i));
                let tris = &table[case];
                if tris.is_empty() {
                    continue;
                }
                for tri in tris {
                    let t = tri.map(|e| {
                        let e = usize::from(e);
                        let (ca, cb) = EDGES[e];
                        let (ia, ib) = (corners[ca], corners[cb]);
                        let slot = ia * 3 + edge_axis(e);
                        if let Some(&m) = made.get(slot).filter(|&&m| m != u32::MAX) {
                            return m;
                        }
                        let (sa, sb) = (sdf[ia], sdf[ib]);
                        let t = if (sa - sb).abs() > 1e-12 { (sa / (sa - sb)).clamp(0.0, 1.0) } else { 0.5 };
                        let oa = corner_offset(ca);
                        let va = base.offset((x + oa[0]) as i32, (y + oa[1]) as i32, (z + oa[2]) as i32);
                        let pa = [(va.x as f32 + 0.5) * vs, (va.y as f32 + 0.5) * vs, (va.z as f32 + 0.5) * vs];
                        let mut p = pa;
                        p[edge_axis(e)] += t * vs;
                        let (c0, c1) = (color[ia], color[ib]);
                        let c = [0, 1, 2].map(|k| (f32::from(c0[k]) * (1.0 - t) + f32::from(c1[k]) * t).round() as u8);
                        let near = if t <= 0.5 {
                            va
                        } else {
                            let ob = corner_offset(cb);
                            base.offset((x + ob[0]) as i32, (y + ob[1]) as i32, (z + ob[2]) as i32)
                        };
                        let label = match semantic {
                            Some(s) => s.label(near).map(|(l, _)| l),
                            None => layer.voxel(near).and_then(|v| v.label()),
                        };
                        let id = mesh.positions.len() as u32;
                        mesh.positions.push(p);
                        mesh.colors.push(c);
                        mesh.labels.push(label);
                        mesh.edges.push((va, edge_axis(e) as u8));
                        if let Some(m) = made.get_mut(slot) {
                            *m = id;
                        }
                        id
                    });
                    mesh.triangles.push(t);
                }
            }
        }
    }
    mesh
}

/// PLY encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    /// `binary_little_endian 1.0`.
    BinaryLittleEndian,
    /// `ascii 1.0`.
    Ascii,
}

/// Writes a mesh as PLY: float x y z, uchar red green blue (and uchar `label`, 255 for unknown,
/// when `with_labels`), faces as `list uchar int`. MeshLab and Open3D read both encodings.
pub fn write_ply<W: Write>(out: W, mesh: &BlockMesh, format: PlyFormat, with_labels: bool) -> Result<(), TsdfError> {
    let mut out = std::io::BufWriter::new(out);
    let fmt = match format {
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::Ascii => "ascii",
    };
    write!(
        out,
        "ply\nformat {fmt} 1.0\ncomment chiro-tsdf marching cubes\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n",
        mesh.positions.len()
    )?;
    if with_labels {
        writeln!(out, "property uchar label")?;
    }
    write!(out, "element face {}\nproperty list uchar int vertex_indices\nend_header\n", mesh.triangles.len())?;
    let label = |i: usize| mesh.labels.get(i).copied().flatten().map_or(u8::MAX, |l| l.0);
    for (i, p) in mesh.positions.iter().enumerate() {
        let c = mesh.colors.get(i).copied().unwrap_or([128; 3]);
        match format {
            PlyFormat::BinaryLittleEndian => {
                for v in p {
                    out.write_all(&v.to_le_bytes())?;
                }
                out.write_all(&c)?;
                if with_labels {
                    out.write_all(&[label(i)])?;
                }
            }
            PlyFormat::Ascii => {
                write!(out, "{} {} {} {} {} {}", p[0], p[1], p[2], c[0], c[1], c[2])?;
                if with_labels {
                    write!(out, " {}", label(i))?;
                }
                writeln!(out)?;
            }
        }
    }
    for t in &mesh.triangles {
        match format {
            PlyFormat::BinaryLittleEndian => {
                out.write_all(&[3u8])?;
                for i in t {
                    out.write_all(&(*i as i32).to_le_bytes())?;
                }
            }
            PlyFormat::Ascii => writeln!(out, "3 {} {} {}", t[0], t[1], t[2])?,
        }
    }
    out.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_has_the_classic_triangle_counts() {
        let t = triangle_table();
        assert!(t[0].is_empty() && t[255].is_empty());
        // One corner: one triangle; two adjacent corners: a quad; the face-ambiguous case of two
        // diagonal corners on one face: two separate triangles.
        assert_eq!(t[0b0000_0001].len(), 1);
        assert_eq!(t[0b0000_0011].len(), 2);
        assert_eq!(t[0b0000_1001].len(), 2);
        // Complements give the same number of triangles wherever no face is ambiguous.
        assert_eq!(t[0b1111_1110].len(), 1);
        // Every case closes: each crossed edge is used.
        for (case, tris) in t.iter().enumerate() {
            let crossed = EDGES.iter().filter(|&&(a, b)| ((case >> a) & 1) != ((case >> b) & 1)).count();
            let mut used: Vec<u8> = tris.iter().flatten().copied().collect();
            used.sort_unstable();
            used.dedup();
            assert_eq!(used.len(), crossed, "case {case}");
        }
    }
}

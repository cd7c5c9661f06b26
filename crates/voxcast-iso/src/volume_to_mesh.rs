//! Marching cubes over an in-memory volume: welded vertices (each edge crossing once), normals
//! from the field's gradient. Whole volumes are swept row by row over bit masks of the samples
//! above the level (classify, count exactly, then write every vertex and face into place in
//! parallel); single blocks go cube by cube with edge keys.

use std::sync::OnceLock;

use rayon::prelude::*;

use crate::case_table::{edge_corners, table};

/// A triangle mesh. `vertices` are `(x, y, z)` in index space scaled by `spacing`
/// (x = last array axis); `faces` index `vertices`; `normals` are unit vectors pointing toward
/// lower values (out of the region above the level), one per vertex.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub faces: Vec<[u32; 3]>,
    /// Per vertex, only from [`block_to_mesh`]: the grid edge it lies on, packed as
    /// [`edge_key`] (`(z, y, x)` the edge's lower end in the block, axis 0 = x, 1 = y, 2 = z),
    /// or [`CUBE_PRIVATE`] for a vertex inside one cube. Empty otherwise.
    pub edge_keys: Vec<u64>,
}

/// The new id of each of `num_vertices` vertices once those no face uses are dropped (in
/// order; `u32::MAX` for a dropped one), or `None` when every vertex is used; `Err(v)` when a
/// face names vertex `v`, which does not exist.
pub fn used_vertex_ids(num_vertices: usize, faces: &[[u32; 3]]) -> Result<Option<Vec<u32>>, u32> {
    let mut new_id = vec![u32::MAX; num_vertices];
    for &v in faces.iter().flatten() {
        *new_id.get_mut(v as usize).ok_or(v)? = 0;
    }
    let mut next = 0u32;
    for id in new_id.iter_mut().filter(|id| **id == 0) {
        *id = next;
        next += 1;
    }
    Ok((next as usize != num_vertices).then_some(new_id))
}

/// The items whose [`used_vertex_ids`] entry is kept, in order.
pub fn kept<T: Copy>(items: &[T], new_id: &[u32]) -> Vec<T> {
    items
        .iter()
        .zip(new_id)
        .filter(|(_, &id)| id != u32::MAX)
        .map(|(&x, _)| x)
        .collect()
}

impl Mesh {
    /// Drops the vertices no face uses (with their normals and edge keys) and renumbers the
    /// faces; the order of the others is kept. A no-op when every vertex is used.
    pub fn drop_unreferenced(&mut self) {
        let Ok(Some(new_id)) = used_vertex_ids(self.vertices.len(), &self.faces) else {
            return;
        };
        self.vertices = kept(&self.vertices, &new_id);
        self.normals = kept(&self.normals, &new_id);
        self.edge_keys = kept(&self.edge_keys, &new_id);
        for v in self.faces.iter_mut().flatten() {
            *v = new_id[*v as usize];
        }
    }
}

/// Bits per coordinate in an [`edge_key`]: blocks up to 2^20 samples per axis.
pub const EDGE_KEY_BITS: u32 = 20;

/// The [`Mesh::edge_keys`] entry of the edge from `(z, y, x)` along `axis`: bit fields
/// `axis | x << 2 | y << 22 | z << 42`, so that decoding is shifts (a linear index needed two
/// divisions per vertex, a few per cent of a cut query).
#[inline]
pub fn edge_key(z: u64, y: u64, x: u64, axis: u64) -> u64 {
    axis | x << 2 | y << (2 + EDGE_KEY_BITS) | z << (2 + 2 * EDGE_KEY_BITS)
}

/// `(z, y, x, axis)` of an [`edge_key`].
#[inline]
pub fn edge_of_key(key: u64) -> (u64, u64, u64, u64) {
    let mask = (1u64 << EDGE_KEY_BITS) - 1;
    (
        key >> (2 + 2 * EDGE_KEY_BITS),
        (key >> (2 + EDGE_KEY_BITS)) & mask,
        (key >> 2) & mask,
        key & 3,
    )
}

/// [`Mesh::edge_keys`] entry of a vertex private to one cube (the centre of an ambiguous case).
pub const CUBE_PRIVATE: u64 = u64::MAX;

/// Values a volume may hold.
pub trait Sample: Copy + Send + Sync {
    /// Integer types: every value is a finite `f32` (no check needed).
    const ALWAYS_FINITE: bool;
    fn value(self) -> f32;
}

macro_rules! sample {
    ($finite:expr; $($t:ty),*) => { $(impl Sample for $t {
        const ALWAYS_FINITE: bool = $finite;
        #[inline] fn value(self) -> f32 { self as f32 }
    })* };
}
sample!(true; u8, u16, i16);
sample!(false; f32, f64);

struct Volume<'a, T> {
    data: &'a [T],
    nz: usize,
    ny: usize,
    nx: usize,
}

impl<T: Sample> Volume<'_, T> {
    #[inline]
    fn at(&self, z: usize, y: usize, x: usize) -> f32 {
        self.data[(z * self.ny + y) * self.nx + x].value()
    }

    /// [`Volume::gradient`] where neighbours may be missing (non-finite): per axis the central
    /// difference if both neighbours are there, else the one-sided one with the neighbour that
    /// is, else 0; `(z, y, x)` itself is finite.
    fn gradient_finite(&self, z: usize, y: usize, x: usize) -> [f32; 3] {
        let c = self.at(z, y, x);
        let p = [z, y, x];
        let n = [self.nz, self.ny, self.nx];
        let mut g = [0f32; 3];
        for (out, a) in g.iter_mut().zip([2usize, 1, 0]) {
            let side = |d: isize| -> Option<f32> {
                let i = p[a] as isize + d;
                if i < 0 || i as usize >= n[a] {
                    return None;
                }
                let mut q = p;
                q[a] = i as usize;
                let v = self.at(q[0], q[1], q[2]);
                v.is_finite().then_some(v)
            };
            *out = match (side(-1), side(1)) {
                (Some(lo), Some(hi)) => 0.5 * (hi - lo),
                (None, Some(hi)) => hi - c,
                (Some(lo), None) => c - lo,
                (None, None) => 0.0,
            };
        }
        g
    }

    /// Central-difference gradient (one-sided at the border), in index units, (x, y, z) order.
    fn gradient(&self, z: usize, y: usize, x: usize) -> [f32; 3] {
        // Interior samples (almost all): central differences without branches.
        if x > 0 && y > 0 && z > 0 && x + 1 < self.nx && y + 1 < self.ny && z + 1 < self.nz {
            let i = (z * self.ny + y) * self.nx + x;
            let (sy, sz) = (self.nx, self.nx * self.ny);
            let v = |k: usize| self.data[k].value();
            return [
                0.5 * (v(i + 1) - v(i - 1)),
                0.5 * (v(i + sy) - v(i - sy)),
                0.5 * (v(i + sz) - v(i - sz)),
            ];
        }
        let d = |lo: f32, hi: f32, span: f32| (hi - lo) / span;
        let gx = if self.nx < 2 {
            0.0
        } else if x == 0 {
            d(self.at(z, y, 0), self.at(z, y, 1), 1.0)
        } else if x == self.nx - 1 {
            d(self.at(z, y, x - 1), self.at(z, y, x), 1.0)
        } else {
            d(self.at(z, y, x - 1), self.at(z, y, x + 1), 2.0)
        };
        let gy = if self.ny < 2 {
            0.0
        } else if y == 0 {
            d(self.at(z, 0, x), self.at(z, 1, x), 1.0)
        } else if y == self.ny - 1 {
            d(self.at(z, y - 1, x), self.at(z, y, x), 1.0)
        } else {
            d(self.at(z, y - 1, x), self.at(z, y + 1, x), 2.0)
        };
        let gz = if self.nz < 2 {
            0.0
        } else if z == 0 {
            d(self.at(0, y, x), self.at(1, y, x), 1.0)
        } else if z == self.nz - 1 {
            d(self.at(z - 1, y, x), self.at(z, y, x), 1.0)
        } else {
            d(self.at(z - 1, y, x), self.at(z + 1, y, x), 2.0)
        };
        [gx, gy, gz]
    }
}

/// `n` scaled to unit length (zero stays zero). Where its squared length overflows or
/// underflows `f32` (gradients of data around 1e20, or 1e-20), it is scaled by its largest
/// component first: normals of such data came out zero.
#[inline]
pub(crate) fn unit(mut n: [f32; 3]) -> [f32; 3] {
    let len2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
    if !(len2.is_finite() && len2 >= f32::MIN_POSITIVE) {
        let m = n.iter().fold(0f32, |a, c| a.max(c.abs()));
        if !(m > 0.0 && m.is_finite()) {
            return if m > 0.0 { [0.0; 3] } else { n };
        }
        n.iter_mut().for_each(|c| *c /= m);
    }
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if len > 0.0 {
        n.iter_mut().for_each(|c| *c /= len);
    }
    n
}

/// A cube-private vertex at the centroid of `ids` (normal: their normals' mean).
fn centroid(mesh: &mut Mesh, ids: &[u32], record_keys: bool) -> u32 {
    let mut p = [0f32; 3];
    let mut nrm = [0f32; 3];
    for &i in ids {
        for k in 0..3 {
            p[k] += mesh.vertices[i as usize][k];
            nrm[k] += mesh.normals[i as usize][k];
        }
    }
    let inv = 1.0 / ids.len() as f32;
    p.iter_mut().for_each(|c| *c *= inv);
    let nrm = unit(nrm);
    mesh.vertices.push(p);
    mesh.normals.push(nrm);
    if record_keys {
        mesh.edge_keys.push(CUBE_PRIVATE);
    }
    (mesh.vertices.len() - 1) as u32
}

const NONE: u32 = u32::MAX;

/// Eight mask bytes at `i` as one word (callers check `i + 8 <= len`).
#[cfg(test)]
#[inline]
fn word(m: &[u8], i: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&m[i..i + 8]);
    u64::from_le_bytes(b)
}

/// True when bytes `i..=i+8` of `row` are all equal (no x-crossing among them).
#[cfg(test)]
#[inline]
fn flat9(row: &[u8], i: usize) -> bool {
    let w = word(row, i);
    w == u64::from(row[i]) * 0x0101_0101_0101_0101 && row[i + 8] == row[i]
}

struct Extractor<'a, T> {
    vol: Volume<'a, T>,
    level: f32,
    spacing: [f32; 3],
    /// Index of the data's first plane in the whole volume (streamed slabs).
    z_offset: usize,
    /// Fill [`Mesh::edge_keys`].
    record_keys: bool,
    /// Cubes `[lo, hi)` along y and x that [`Extractor::slab`] triangulates (the rest of the
    /// block is halo for the gradients).
    cells_y: (usize, usize),
    cells_x: (usize, usize),
}

impl<T: Sample> Extractor<'_, T> {
    /// Position and unit normal of the crossing on the edge from `p0 = (z, y, x)` one step
    /// along `axis` (0 = x, 1 = y, 2 = z).
    #[inline]
    fn vertex_data(&self, p0: [usize; 3], axis: usize) -> ([f32; 3], [f32; 3]) {
        let mut p1 = p0;
        p1[2 - axis] += 1;
        let (ny, nx) = (self.vol.ny, self.vol.nx);
        let [z, y, x] = p0;
        let i0 = (z * ny + y) * nx + x;
        let strides = [1, nx, nx * ny];
        let i1 = i0 + strides[axis];
        let v = |k: usize| self.vol.data[k].value();
        let (v0, v1) = (v(i0), v(i1));
        // Both ends inside: central differences from flat indices (the same values as
        // `Volume::gradient`), else the general gradient.
        let (g0, g1) = if x > 0
            && y > 0
            && z > 0
            && p1[2] + 1 < nx
            && p1[1] + 1 < ny
            && p1[0] + 1 < self.vol.nz
        {
            let g = |i: usize| strides.map(|s| 0.5 * (v(i + s) - v(i - s)));
            (g(i0), g(i1))
        } else {
            (
                self.vol.gradient(p0[0], p0[1], p0[2]),
                self.vol.gradient(p1[0], p1[1], p1[2]),
            )
        };
        // Next to missing samples: differences that skip them (an edge with a vertex has
        // finite ends, so its own difference is always there).
        let (g0, g1) = if T::ALWAYS_FINITE || g0.iter().chain(&g1).all(|g| g.is_finite()) {
            (g0, g1)
        } else {
            (
                self.vol.gradient_finite(p0[0], p0[1], p0[2]),
                self.vol.gradient_finite(p1[0], p1[1], p1[2]),
            )
        };
        let t = if v1 != v0 {
            ((self.level - v0) / (v1 - v0)).clamp(0.0, 1.0)
        } else {
            0.5
        };
        let mut pos = [x as f32, y as f32, (z + self.z_offset) as f32];
        pos[axis] += t;
        let mut n = [0f32; 3];
        for i in 0..3 {
            // Gradients in world units, then pointing toward lower values.
            n[i] = -((1.0 - t) * g0[i] + t * g1[i]) / self.spacing[i];
        }
        let n = unit(n);
        (
            [
                pos[0] * self.spacing[0],
                pos[1] * self.spacing[1],
                pos[2] * self.spacing[2],
            ],
            n,
        )
    }

    fn vertex(&self, mesh: &mut Mesh, p0: [usize; 3], axis: usize) -> u32 {
        let (pos, n) = self.vertex_data(p0, axis);
        mesh.vertices.push(pos);
        mesh.normals.push(n);
        if self.record_keys {
            mesh.edge_keys.push(edge_key(
                p0[0] as u64,
                p0[1] as u64,
                p0[2] as u64,
                axis as u64,
            ));
        }
        (mesh.vertices.len() - 1) as u32
    }

    /// Above-the-level flags of plane `z` into `out`, one byte per sample.
    #[cfg(test)]
    fn mask(&self, z: usize, out: &mut [u8]) {
        let n = self.vol.ny * self.vol.nx;
        for (o, v) in out.iter_mut().zip(&self.vol.data[z * n..(z + 1) * n]) {
            *o = u8::from(v.value() > self.level);
        }
    }

    /// x/y-edge vertices of plane `z` (mask `m`) into `ex` (ny·(nx−1)) and `ey` ((ny−1)·nx).
    #[cfg(test)]
    fn plane_edges(&self, mesh: &mut Mesh, z: usize, m: &[u8], ex: &mut [u32], ey: &mut [u32]) {
        let nx = self.vol.nx;
        // Only the edges of the cubes being triangulated: x-edges x in [cx0, cx1) on rows
        // cy0..=cy1, y-edges on rows [cy0, cy1) at x in cx0..=cx1 (halo samples around a block's
        // cubes are read for gradients only).
        let (cy0, cy1) = self.cells_y;
        let (cx0, cx1) = self.cells_x;
        // No reset: only crossing edges are ever looked up (the case table uses crossing edges
        // only), and those are all written here.
        for y in cy0..=cy1 {
            let row = &m[y * nx..(y + 1) * nx];
            let mut x = cx0;
            while x < cx1 {
                // Skip runs of eight edges without a crossing.
                if x + 9 <= nx && flat9(row, x) {
                    x += 8;
                    continue;
                }
                if row[x] != row[x + 1] {
                    ex[y * (nx - 1) + x] = self.vertex(mesh, [z, y, x], 0);
                }
                x += 1;
            }
            if y < cy1 {
                let next = &m[(y + 1) * nx..(y + 2) * nx];
                let mut x = cx0;
                while x <= cx1 {
                    if x + 8 <= nx && word(row, x) == word(next, x) {
                        x += 8;
                        continue;
                    }
                    if row[x] != next[x] {
                        ey[y * nx + x] = self.vertex(mesh, [z, y, x], 1);
                    }
                    x += 1;
                }
            }
        }
    }

    /// Marching cubes over layers `z0..z1` on the calling thread, one cube at a time: the
    /// plain reference [`Extractor::block_sweep`] is checked against (same output, bit for
    /// bit).
    #[cfg(test)]
    fn slab(&self, z0: usize, z1: usize) -> Mesh {
        let (ny, nx) = (self.vol.ny, self.vol.nx);
        let mut mesh = Mesh::default();
        // Rolling buffers, allocated once per slab.
        let (mut m0, mut m1) = (vec![0u8; ny * nx], vec![0u8; ny * nx]);
        let (mut ex0, mut ex1) = (vec![NONE; ny * (nx - 1)], vec![NONE; ny * (nx - 1)]);
        let (mut ey0, mut ey1) = (vec![NONE; (ny - 1) * nx], vec![NONE; (ny - 1) * nx]);
        let mut ez = vec![NONE; ny * nx];
        self.mask(z0, &mut m0);
        self.plane_edges(&mut mesh, z0, &m0, &mut ex0, &mut ey0);
        let tab = table();
        for z in z0..z1 {
            if z == z0 + 1 {
                reserve_for_layers(&mut mesh, z1 - z0, self.record_keys);
            }
            self.mask(z + 1, &mut m1);
            self.plane_edges(&mut mesh, z + 1, &m1, &mut ex1, &mut ey1);
            // Vertical edges of this layer's cubes.
            for y in self.cells_y.0..=self.cells_y.1 {
                let (mut i, end) = (y * nx + self.cells_x.0, y * nx + self.cells_x.1 + 1);
                while i < end {
                    if i + 8 <= end && word(&m0, i) == word(&m1, i) {
                        i += 8;
                        continue;
                    }
                    if m0[i] != m1[i] {
                        ez[i] = self.vertex(&mut mesh, [z, y, i - y * nx], 2);
                    }
                    i += 1;
                }
            }
            // The five id arrays a cube's edges live in, and each edge's (array, offset from the
            // cube's base index in that array).
            let arrays: [&[u32]; 5] = [&ex0, &ex1, &ey0, &ey1, &ez];
            let edge_slots: [(usize, usize); 12] = std::array::from_fn(|e| {
                let (a, _) = edge_corners(e);
                let (cx, cy, cz) = (a & 1, (a >> 1) & 1, (a >> 2) & 1);
                match e / 4 {
                    0 => (cz, cy * (nx - 1)),
                    1 => (2 + cz, cx),
                    _ => (4, cy * nx + cx),
                }
            });
            for y in self.cells_y.0..self.cells_y.1 {
                let (r00, r01) = (&m0[y * nx..(y + 1) * nx], &m0[(y + 1) * nx..(y + 2) * nx]);
                let (r10, r11) = (&m1[y * nx..(y + 1) * nx], &m1[(y + 1) * nx..(y + 2) * nx]);
                let mut x = self.cells_x.0;
                while x < self.cells_x.1 {
                    // Eight cubes whose 36 corners all agree have no surface.
                    if x + 9 <= nx
                        && flat9(r00, x)
                        && word(r01, x) == word(r00, x)
                        && word(r10, x) == word(r00, x)
                        && word(r11, x) == word(r00, x)
                        && r01[x + 8] == r00[x]
                        && r10[x + 8] == r00[x]
                        && r11[x + 8] == r00[x]
                    {
                        x += 8;
                        continue;
                    }
                    // Corner c = x + 2y + 4z of the cube.
                    let case = usize::from(r00[x])
                        | usize::from(r00[x + 1]) << 1
                        | usize::from(r01[x]) << 2
                        | usize::from(r01[x + 1]) << 3
                        | usize::from(r10[x]) << 4
                        | usize::from(r10[x + 1]) << 5
                        | usize::from(r11[x]) << 6
                        | usize::from(r11[x + 1]) << 7;
                    if case == 0 || case == 255 {
                        x += 1;
                        continue;
                    }
                    let (bx, by) = (y * (nx - 1) + x, y * nx + x);
                    let bases = [bx, bx, by, by, by];
                    for lp in &tab[case] {
                        let mut ids = [NONE; 13];
                        for (k, &e) in lp.edges.iter().enumerate() {
                            let (sel, delta) = edge_slots[e as usize];
                            ids[k] = arrays[sel][bases[sel] + delta];
                        }
                        let n = lp.edges.len();
                        debug_assert!(!ids[..n].contains(&NONE));
                        if ids[..n].contains(&NONE) {
                            continue;
                        }
                        if lp.center {
                            ids[n] = centroid(&mut mesh, &ids[..n], self.record_keys);
                        }
                        for t in lp.triangles() {
                            mesh.faces.push([ids[t[0]], ids[t[1]], ids[t[2]]]);
                        }
                    }
                    x += 1;
                }
            }
            std::mem::swap(&mut ex0, &mut ex1);
            std::mem::swap(&mut ey0, &mut ey1);
            std::mem::swap(&mut m0, &mut m1);
        }
        mesh
    }
}

/// The two corners (indices into [`CubeWord::corners`]) each mask's edges join.
const MASK_ENDS: [(usize, usize); 8] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (4, 6),
    (0, 4),
    (2, 6),
];

/// 64 cubes of a cube row (cube x at bit x % 64 of word `w`): their corner bits, rows `a`, `b`
/// (y, y + 1) of the lower plane and `c`, `d` of the upper one, and the crossing masks of their
/// edges in [`edge_mask`] order (x-edges limited to `x_edges`).
struct CubeWord {
    corners: [u64; 8],
    masks: [u64; 8],
    /// Cubes whose eight corners are all finite (every cube when the volume is).
    valid: u64,
}

/// The 8 corner words (in [`CubeWord::corners`] order) of rows `a, b` (lower plane) and `c, d`.
#[inline]
fn corner_words([a, b, c, d]: [&[u64]; 4], w: usize) -> [u64; 8] {
    [
        a[w],
        shr1(a, w),
        b[w],
        shr1(b, w),
        c[w],
        shr1(c, w),
        d[w],
        shr1(d, w),
    ]
}

impl CubeWord {
    /// `finite`: the finiteness bits of the same rows where the volume has NaN or infinite
    /// samples (missing data): edges with a non-finite end carry no vertex, and cubes with a
    /// non-finite corner no triangles.
    #[inline]
    fn new(rows: [&[u64]; 4], w: usize, x_edges: u64, finite: Option<[&[u64]; 4]>) -> Self {
        let k = corner_words(rows, w);
        let mut masks = [
            (k[0] ^ k[1]) & x_edges,
            (k[2] ^ k[3]) & x_edges,
            (k[4] ^ k[5]) & x_edges,
            (k[6] ^ k[7]) & x_edges,
            k[0] ^ k[2],
            k[4] ^ k[6],
            k[0] ^ k[4],
            k[2] ^ k[6],
        ];
        let mut valid = u64::MAX;
        if let Some(f) = finite {
            let f = corner_words(f, w);
            for (m, (i, j)) in masks.iter_mut().zip(MASK_ENDS) {
                *m &= f[i] & f[j];
            }
            valid = f.iter().fold(u64::MAX, |v, &x| v & x);
        }
        CubeWord {
            corners: k,
            masks,
            valid,
        }
    }

    /// Moves `next` past the crossings of the cube at `bit`, emitting nothing (a cube with a
    /// non-finite corner: its finite edges' vertices keep their ids).
    #[inline]
    fn skip(&self, bit: u32, next: &mut [u32; 8]) {
        for (n, m) in next.iter_mut().zip(self.masks) {
            *n += ((m >> bit) & 1) as u32;
        }
    }

    /// The cubes among `cubes` with corners on both sides of the level.
    #[inline]
    fn active(&self, cubes: u64) -> u64 {
        let all = self.corners.iter().fold(u64::MAX, |m, &c| m & c);
        let any = self.corners.iter().fold(0, |m, &c| m | c);
        any & !all & cubes
    }

    /// The case (corner c = x + 2y + 4z) of the cube at `bit`.
    #[inline]
    fn case(&self, bit: u32) -> usize {
        self.corners
            .iter()
            .enumerate()
            .fold(0, |case, (i, &c)| case | (((c >> bit) & 1) as usize) << i)
    }

    /// The vertex ids of the crossing edges of the cube at `bit` (slot = edge number; slots 12..
    /// are left for centre vertices), from `next`, each mask's id of its next crossing, which
    /// then moves past this cube's edges. Every crossing of a mask at x lies on cube x (or
    /// past the last cube), so counting each active cube's bits keeps `next` exact.
    #[inline]
    fn edge_ids(&self, bit: u32, fc: &FlatCase, next: &mut [u32; 8]) -> [u32; 16] {
        // This cube's bit of each mask (its edges at x; those one sample on come after them).
        let here: [u32; 8] = std::array::from_fn(|m| ((self.masks[m] >> bit) & 1) as u32);
        let mut ids = [NONE; 16];
        for &[e, m, on] in &fc.edges {
            let m = usize::from(m) & 7;
            ids[usize::from(e) & 15] = next[m] + (here[m] & u32::from(on));
        }
        for (n, h) in next.iter_mut().zip(here) {
            *n += h;
        }
        ids
    }
}

/// Reserves room for `layers` cube layers from what the first one produced (avoids regrowing
/// a block's mesh layer by layer).
fn reserve_for_layers(mesh: &mut Mesh, layers: usize, keys: bool) {
    mesh.vertices.reserve(mesh.vertices.len() * layers * 5 / 4);
    let room = mesh.vertices.capacity();
    mesh.normals
        .reserve(room.saturating_sub(mesh.normals.len()));
    if keys {
        mesh.edge_keys
            .reserve(room.saturating_sub(mesh.edge_keys.len()));
    }
    mesh.faces.reserve(mesh.faces.len() * layers * 5 / 4);
}

/// Bits `x` in `[lo, hi)` of a row of `rw` mask words.
fn bit_range(rw: usize, lo: usize, hi: usize) -> Vec<u64> {
    (0..rw)
        .map(|w| {
            let base = w * 64;
            let (from, to) = (
                lo.saturating_sub(base).min(64),
                hi.saturating_sub(base).min(64),
            );
            match to - from.min(to) {
                0 => 0,
                64 => u64::MAX,
                n => ((1u64 << n) - 1) << from,
            }
        })
        .collect()
}

impl<T: Sample> Extractor<'_, T> {
    /// Above-the-level bits of rows `cells_y.0 ..= cells_y.1` of plane `z` into `out` (`rw`
    /// words per row).
    /// (Blocks are checked for non-finite samples whole, halo included, before the sweep.)
    fn block_bits(&self, z: usize, rw: usize, out: &mut [u64]) {
        let (ny, nx) = (self.vol.ny, self.vol.nx);
        let (cy0, cy1) = self.cells_y;
        for (r, y) in (cy0..=cy1).enumerate() {
            let at = (z * ny + y) * nx;
            mask_row(
                &self.vol.data[at..at + nx],
                self.level,
                &mut out[r * rw..(r + 1) * rw],
            );
        }
    }

    /// Finiteness bits of the same rows (blocks with missing samples).
    fn block_finite(&self, z: usize, rw: usize, out: &mut [u64]) {
        let (ny, nx) = (self.vol.ny, self.vol.nx);
        let (cy0, cy1) = self.cells_y;
        for (r, y) in (cy0..=cy1).enumerate() {
            let at = (z * ny + y) * nx;
            finite_row(&self.vol.data[at..at + nx], &mut out[r * rw..(r + 1) * rw]);
        }
    }

    /// The x- and y-edge vertices of plane `z` (bits from [`Extractor::block_bits`], and
    /// `finite` ones where samples are missing) in [`Extractor::plane_edges`]' order, and each
    /// row's first x-edge and y-edge vertex id.
    #[allow(clippy::too_many_arguments)]
    fn block_plane_edges(
        &self,
        mesh: &mut Mesh,
        z: usize,
        bits: &[u64],
        finite: Option<&[u64]>,
        rw: usize,
        x_edges: &[u64],
        columns: &[u64],
        xbase: &mut [u32],
        ybase: &mut [u32],
    ) {
        let (cy0, rows) = (self.cells_y.0, xbase.len());
        for r in 0..rows {
            let row = &bits[r * rw..(r + 1) * rw];
            let f = finite.map(|f| &f[r * rw..(r + 1) * rw]);
            xbase[r] = mesh.vertices.len() as u32;
            let xs = (0..rw).map(|w| {
                let c = (row[w] ^ shr1(row, w)) & x_edges[w];
                f.map_or(c, |f| c & f[w] & shr1(f, w))
            });
            self.block_row_vertices(mesh, [z, cy0 + r], 0, xs);
            if r + 1 < rows {
                let next = &bits[(r + 1) * rw..(r + 2) * rw];
                let f1 = finite.map(|f| &f[(r + 1) * rw..(r + 2) * rw]);
                ybase[r] = mesh.vertices.len() as u32;
                let ys = (0..rw).map(|w| {
                    let c = (row[w] ^ next[w]) & columns[w];
                    match (f, f1) {
                        (Some(f), Some(f1)) => c & f[w] & f1[w],
                        _ => c,
                    }
                });
                self.block_row_vertices(mesh, [z, cy0 + r], 1, ys);
            }
        }
    }

    /// The vertices on the crossing edges of row (z, y) along `axis` (0 = x, 1 = y, 2 = z),
    /// bit x % 64 of word x / 64 of `crossings` marking the edge from x, in x order.
    fn block_row_vertices(
        &self,
        mesh: &mut Mesh,
        [z, y]: [usize; 2],
        axis: usize,
        crossings: impl Iterator<Item = u64>,
    ) {
        for (w, mut c) in crossings.enumerate() {
            while c != 0 {
                let x = w * 64 + c.trailing_zeros() as usize;
                c &= c - 1;
                self.vertex(mesh, [z, y, x], axis);
            }
        }
    }

    /// [`Extractor::slab`] from bit masks, 64 samples per word: the same vertices, normals,
    /// edge keys and faces in the same order (a test checks it bit for bit), for a fraction of
    /// the classification cost. Vertex ids are ranks: a row's crossings of one kind are
    /// numbered in x order from the row's first id, so a cube finds its edges' ids by
    /// counting, as [`Sweep::layer_cubes`] does, without id arrays.
    fn block_sweep(&self, z0: usize, z1: usize, missing: bool) -> Mesh {
        let nx = self.vol.nx;
        let (cy0, cy1) = self.cells_y;
        let (cx0, cx1) = self.cells_x;
        let rw = nx.div_ceil(64);
        let rows = cy1 - cy0 + 1;
        // x-edges and cubes at x in [cx0, cx1); y- and z-edges at x in [cx0, cx1].
        let x_edges = bit_range(rw, cx0, cx1);
        let columns = bit_range(rw, cx0, cx1 + 1);
        let mut mesh = Mesh::default();
        let (mut bits0, mut bits1) = (vec![0u64; rows * rw], vec![0u64; rows * rw]);
        let (mut xb0, mut xb1) = (vec![0u32; rows], vec![0u32; rows]);
        let (mut yb0, mut yb1) = (vec![0u32; rows], vec![0u32; rows]);
        let mut zb = vec![0u32; rows];
        // Finiteness bits of the two planes, where samples are missing.
        let fin_len = if missing { rows * rw } else { 0 };
        let (mut fin0, mut fin1) = (vec![0u64; fin_len], vec![0u64; fin_len]);
        self.block_bits(z0, rw, &mut bits0);
        if missing {
            self.block_finite(z0, rw, &mut fin0);
        }
        self.block_plane_edges(
            &mut mesh,
            z0,
            &bits0,
            missing.then_some(fin0.as_slice()),
            rw,
            &x_edges,
            &columns,
            &mut xb0,
            &mut yb0,
        );
        let flat = flat_table();
        for z in z0..z1 {
            if z == z0 + 1 {
                reserve_for_layers(&mut mesh, z1 - z0, self.record_keys);
            }
            self.block_bits(z + 1, rw, &mut bits1);
            if missing {
                self.block_finite(z + 1, rw, &mut fin1);
            }
            self.block_plane_edges(
                &mut mesh,
                z + 1,
                &bits1,
                missing.then_some(fin1.as_slice()),
                rw,
                &x_edges,
                &columns,
                &mut xb1,
                &mut yb1,
            );
            // Vertical edges of this layer's cubes.
            for (r, base) in zb.iter_mut().enumerate() {
                *base = mesh.vertices.len() as u32;
                let zs = (0..rw).map(|w| {
                    let i = r * rw + w;
                    let c = (bits0[i] ^ bits1[i]) & columns[w];
                    if missing {
                        c & fin0[i] & fin1[i]
                    } else {
                        c
                    }
                });
                self.block_row_vertices(&mut mesh, [z, cy0 + r], 2, zs);
            }
            for r in 0..rows - 1 {
                let (a, b) = (
                    &bits0[r * rw..(r + 1) * rw],
                    &bits0[(r + 1) * rw..(r + 2) * rw],
                );
                let (c, d) = (
                    &bits1[r * rw..(r + 1) * rw],
                    &bits1[(r + 1) * rw..(r + 2) * rw],
                );
                // Per mask (the order of `edge_mask`): the id of its next crossing edge.
                let mut next = [
                    xb0[r],
                    xb0[r + 1],
                    xb1[r],
                    xb1[r + 1],
                    yb0[r],
                    yb1[r],
                    zb[r],
                    zb[r + 1],
                ];
                let finite = missing.then(|| {
                    [
                        &fin0[r * rw..(r + 1) * rw],
                        &fin0[(r + 1) * rw..(r + 2) * rw],
                        &fin1[r * rw..(r + 1) * rw],
                        &fin1[(r + 1) * rw..(r + 2) * rw],
                    ]
                });
                for (w, &cubes) in x_edges.iter().enumerate() {
                    let cw = CubeWord::new([a, b, c, d], w, cubes, finite);
                    let mut act = cw.active(cubes);
                    while act != 0 {
                        let bit = act.trailing_zeros();
                        act &= act - 1;
                        if (cw.valid >> bit) & 1 == 0 {
                            cw.skip(bit, &mut next);
                            continue;
                        }
                        let fc = &flat[cw.case(bit)];
                        let mut ids = cw.edge_ids(bit, fc, &mut next);
                        for (k, lp) in fc.centers.iter().enumerate() {
                            let mut loop_ids = [NONE; 12];
                            for (slot, &e) in loop_ids.iter_mut().zip(lp) {
                                *slot = ids[usize::from(e) & 15];
                            }
                            ids[12 + k] =
                                centroid(&mut mesh, &loop_ids[..lp.len()], self.record_keys);
                        }
                        for t in &fc.tris {
                            mesh.faces.push(t.map(|s| ids[usize::from(s) & 15]));
                        }
                    }
                }
            }
            std::mem::swap(&mut bits0, &mut bits1);
            std::mem::swap(&mut fin0, &mut fin1);
            std::mem::swap(&mut xb0, &mut xb1);
            std::mem::swap(&mut yb0, &mut yb1);
        }
        mesh
    }
}

/// One case of the table, flattened for the row-sweeping extractor.
struct FlatCase {
    /// Crossing edges, each as (edge, its mask in a cube row, one sample after the cube's x);
    /// see [`edge_mask`].
    edges: Vec<[u8; 3]>,
    /// Loops triangulated around a centre vertex, in table order.
    centers: Vec<Vec<u8>>,
    /// Triangles in table order; slot `e < 12` is edge `e`, `12 + k` the centre of loop
    /// `centers[k]`.
    tris: Vec<[u8; 3]>,
}

fn flat_table() -> &'static [FlatCase; 256] {
    static FLAT: OnceLock<[FlatCase; 256]> = OnceLock::new();
    FLAT.get_or_init(|| {
        std::array::from_fn(|case| {
            let mut fc = FlatCase {
                edges: Vec::new(),
                centers: Vec::new(),
                tris: Vec::new(),
            };
            for lp in &table()[case] {
                fc.edges.extend(lp.edges.iter().map(|&e| {
                    let (m, on) = edge_mask(usize::from(e));
                    [e, m as u8, u8::from(on)]
                }));
                let centre = 12 + fc.centers.len() as u8;
                if lp.center {
                    fc.centers.push(lp.edges.clone());
                }
                let slot = |i: usize| lp.edges.get(i).copied().unwrap_or(centre);
                fc.tris
                    .extend(lp.triangles().map(|t| [slot(t[0]), slot(t[1]), slot(t[2])]));
            }
            fc
        })
    })
}

/// Which of a cube row's eight crossing masks holds edge `e`, and whether the edge sits one
/// sample after the cube's x (masks: 0–3 x-edges of rows (y, z), (y+1, z), (y, z+1),
/// (y+1, z+1); 4–5 y-edges of row y in planes z, z+1; 6–7 z-edges of rows y, y+1).
fn edge_mask(e: usize) -> (usize, bool) {
    let (a, _) = edge_corners(e);
    let (cx, cy, cz) = (a & 1, (a >> 1) & 1, (a >> 2) & 1);
    match e / 4 {
        0 => (2 * cz + cy, false),
        1 => (4 + cz, cx == 1),
        _ => (6 + cy, cx == 1),
    }
}

/// Bits `x + 1` of a row of mask words, at bit `x` (the next word's first bit shifted in).
#[inline]
fn shr1(r: &[u64], w: usize) -> u64 {
    let hi = r.get(w + 1).map_or(0, |n| n << 63);
    (r[w] >> 1) | hi
}

/// Above-the-level bits of one row of samples, 64 per word, bit `x % 64` of word `x / 64`;
/// whether every sample is finite.
#[inline]
fn mask_row<T: Sample>(row: &[T], level: f32, out: &mut [u64]) -> bool {
    // One flag byte per sample (vectorises), then eight flags to eight bits at a time: the
    // multiply moves byte i's low bit to bit 56 + i without carries into those bits.
    let pack = |flags: &[u8; 64]| -> u64 {
        let mut w = 0u64;
        for (j, f) in flags.chunks_exact(8).enumerate() {
            let mut b = [0u8; 8];
            b.copy_from_slice(f);
            w |= (u64::from_le_bytes(b).wrapping_mul(0x0102_0408_1020_4080) >> 56) << (8 * j);
        }
        w
    };
    let mut chunks = row.chunks_exact(64);
    // Float samples: a finiteness flag in the same pass (one more compare per sample).
    let mut finite = 1u8;
    for (o, c) in out.iter_mut().zip(&mut chunks) {
        let mut flags = [0u8; 64];
        for (f, v) in flags.iter_mut().zip(c) {
            let x = v.value();
            *f = u8::from(x > level);
            if !T::ALWAYS_FINITE {
                finite &= u8::from(x.is_finite());
            }
        }
        *o = pack(&flags);
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        // The same packing over a zero-padded word (short rows: blocks of a cut query are
        // mostly remainder).
        let mut flags = [0u8; 64];
        for (f, v) in flags.iter_mut().zip(rest) {
            let x = v.value();
            *f = u8::from(x > level);
            if !T::ALWAYS_FINITE {
                finite &= u8::from(x.is_finite());
            }
        }
        out[row.len() / 64] = pack(&flags);
    }
    finite != 0
}

/// Finiteness bits of one row (bit x set when sample x is finite), padding bits clear.
fn finite_row<T: Sample>(row: &[T], out: &mut [u64]) {
    out.fill(0);
    for (x, v) in row.iter().enumerate() {
        if v.value().is_finite() {
            out[x / 64] |= 1 << (x % 64);
        }
    }
}

/// The volume's above-the-level bits, plane by plane, each row padded to `rw` words (padding
/// bits clear), and the word masks of valid x-edges / cubes (`x < nx − 1`).
struct Bits {
    words: Vec<u64>,
    ny: usize,
    rw: usize,
    xvalid: Vec<u64>,
    /// Finiteness bits in the same layout, where the volume has non-finite samples.
    finite: Option<Vec<u64>>,
}

impl Bits {
    #[inline]
    fn row(&self, plane: usize, y: usize) -> &[u64] {
        let i = (plane * self.ny + y) * self.rw;
        &self.words[i..i + self.rw]
    }

    #[inline]
    fn finite_row(&self, plane: usize, y: usize) -> Option<&[u64]> {
        let i = (plane * self.ny + y) * self.rw;
        self.finite.as_ref().map(|f| &f[i..i + self.rw])
    }

    /// Crossing x-edges of row `y` of `plane`, word `w` (edges with both ends finite).
    #[inline]
    fn xcross(&self, plane: usize, y: usize, w: usize) -> u64 {
        let r = self.row(plane, y);
        let c = (r[w] ^ shr1(r, w)) & self.xvalid[w];
        match self.finite_row(plane, y) {
            Some(f) => c & f[w] & shr1(f, w),
            None => c,
        }
    }

    /// Crossing edges between row (`p0`, `y0`) and row (`p1`, `y1`) (a y- or z-edge), word `w`.
    #[inline]
    fn cross(&self, (p0, y0): (usize, usize), (p1, y1): (usize, usize), w: usize) -> u64 {
        let c = self.row(p0, y0)[w] ^ self.row(p1, y1)[w];
        match (self.finite_row(p0, y0), self.finite_row(p1, y1)) {
            (Some(f0), Some(f1)) => c & f0[w] & f1[w],
            _ => c,
        }
    }
}

/// Centroid vertices and triangles of one cube layer.
#[derive(Clone, Copy, Default)]
struct LayerCounts {
    centroids: usize,
    triangles: usize,
}

/// One parallel job of the generation pass: a run of consecutive output vertices and faces.
enum Job<'m> {
    /// The x/y-edge vertices of the first plane.
    FirstPlane {
        verts: &'m mut [[f32; 3]],
        normals: &'m mut [[f32; 3]],
    },
    /// Layer `li`: the x/y-edge vertices of its top plane, its z-edge vertices, its centroids
    /// and its triangles.
    Layer {
        li: usize,
        verts: &'m mut [[f32; 3]],
        normals: &'m mut [[f32; 3]],
        faces: &'m mut [[u32; 3]],
    },
}

/// Where the generation pass looks up vertex ids: per (local plane, row) the first id of the
/// row's x-edge vertices and the first of its y-edge vertices, per (layer, row) the first id of
/// its z-edge vertices.
struct Ids {
    xbase: Vec<u32>,
    ybase: Vec<u32>,
    zbase: Vec<u32>,
}

/// Where a layer's cubes write: vertex ids, and the layer's output slices (centroids from
/// `cent_at` in `verts`/`normals`, ids from `cent_id`).
struct CubeOut<'o> {
    ids: &'o Ids,
    cent_at: usize,
    cent_id: u32,
    verts: &'o mut [[f32; 3]],
    normals: &'o mut [[f32; 3]],
    faces: &'o mut [[u32; 3]],
}

/// The row-sweeping extractor over local planes `l0 ..` of an [`Extractor`]'s data: pass 1
/// classifies every sample into [`Bits`] and counts each row's x/y-edge crossings, pass 2
/// counts z-edges, centroids and triangles per layer, pass 3 writes every vertex and face
/// straight into place (vertex ids come from crossing ranks within rows).
struct Sweep<'e, 'a, T> {
    ex: &'e Extractor<'a, T>,
    bits: Bits,
    /// Data plane of local plane 0.
    l0: usize,
}

impl<T: Sample> Sweep<'_, '_, T> {
    /// Writes the vertices of crossing x- and y-edges of local plane `q`, row by row (x-edges
    /// of a row, then the y-edges from it to the next), from index `k` on; returns the end.
    fn emit_plane(
        &self,
        q: usize,
        verts: &mut [[f32; 3]],
        normals: &mut [[f32; 3]],
        mut k: usize,
    ) -> usize {
        let bits = &self.bits;
        let (ny, z) = (self.ex.vol.ny, q + self.l0);
        for y in 0..ny {
            for w in 0..bits.rw {
                let mut c = bits.xcross(q, y, w);
                while c != 0 {
                    let x = w * 64 + c.trailing_zeros() as usize;
                    c &= c - 1;
                    (verts[k], normals[k]) = self.ex.vertex_data([z, y, x], 0);
                    k += 1;
                }
            }
            if y + 1 < ny {
                for w in 0..bits.rw {
                    let mut c = bits.cross((q, y), (q, y + 1), w);
                    while c != 0 {
                        let x = w * 64 + c.trailing_zeros() as usize;
                        c &= c - 1;
                        (verts[k], normals[k]) = self.ex.vertex_data([z, y, x], 1);
                        k += 1;
                    }
                }
            }
        }
        k
    }

    /// Writes the vertices of crossing z-edges of layer `li`, row by row, from index `k` on;
    /// returns the end.
    fn emit_z(
        &self,
        li: usize,
        verts: &mut [[f32; 3]],
        normals: &mut [[f32; 3]],
        mut k: usize,
    ) -> usize {
        let bits = &self.bits;
        let z = li + self.l0;
        for y in 0..self.ex.vol.ny {
            for w in 0..bits.rw {
                let mut c = bits.cross((li, y), (li + 1, y), w);
                while c != 0 {
                    let x = w * 64 + c.trailing_zeros() as usize;
                    c &= c - 1;
                    (verts[k], normals[k]) = self.ex.vertex_data([z, y, x], 2);
                    k += 1;
                }
            }
        }
        k
    }

    /// Triangles and centroids of cube layer `li` (local planes `li`, `li + 1`), written to
    /// `out` in cube order, or with `out = None` only counted.
    fn layer_cubes(&self, li: usize, mut out: Option<CubeOut<'_>>) -> LayerCounts {
        let bits = &self.bits;
        let (ny, rw) = (self.ex.vol.ny, bits.rw);
        let flat = flat_table();
        let z = li + self.l0;
        let mut counts = LayerCounts::default();
        for y in 0..ny - 1 {
            let (a, b) = (bits.row(li, y), bits.row(li, y + 1));
            let (c, d) = (bits.row(li + 1, y), bits.row(li + 1, y + 1));
            // Per mask: the id of its next crossing edge. Every crossing of a mask at x lies on
            // cube x (or x = nx − 1, past the last cube), so counting each active cube's bits
            // once it is done keeps this exact without counting whole words.
            let mut next = [0u32; 8];
            if let Some(o) = &out {
                let (p0, p1) = (li * ny, (li + 1) * ny);
                next = [
                    o.ids.xbase[p0 + y],
                    o.ids.xbase[p0 + y + 1],
                    o.ids.xbase[p1 + y],
                    o.ids.xbase[p1 + y + 1],
                    o.ids.ybase[p0 + y],
                    o.ids.ybase[p1 + y],
                    o.ids.zbase[p0 + y],
                    o.ids.zbase[p0 + y + 1],
                ];
            }
            let finite = match (
                bits.finite_row(li, y),
                bits.finite_row(li, y + 1),
                bits.finite_row(li + 1, y),
                bits.finite_row(li + 1, y + 1),
            ) {
                (Some(fa), Some(fb), Some(fc), Some(fd)) => Some([fa, fb, fc, fd]),
                _ => None,
            };
            for w in 0..rw {
                let xv = bits.xvalid[w];
                let cw = CubeWord::new([a, b, c, d], w, xv, finite);
                let mut act = cw.active(xv);
                while act != 0 {
                    let bit = act.trailing_zeros();
                    act &= act - 1;
                    if (cw.valid >> bit) & 1 == 0 {
                        cw.skip(bit, &mut next);
                        continue;
                    }
                    let fc = &flat[cw.case(bit)];
                    let Some(o) = &mut out else {
                        counts.triangles += fc.tris.len();
                        counts.centroids += fc.centers.len();
                        continue;
                    };
                    let mut ids = cw.edge_ids(bit, fc, &mut next);
                    for (k, lp) in fc.centers.iter().enumerate() {
                        let at = o.cent_at + counts.centroids;
                        let x = w * 64 + bit as usize;
                        (o.verts[at], o.normals[at]) = self.centroid([z, y, x], lp);
                        ids[12 + k] = o.cent_id + counts.centroids as u32;
                        counts.centroids += 1;
                    }
                    for t in &fc.tris {
                        o.faces[counts.triangles] = t.map(|s| ids[usize::from(s) & 15]);
                        counts.triangles += 1;
                    }
                }
            }
        }
        counts
    }

    /// The cube-private vertex of a centre loop of cube `(z, y, x)`: the mean of its edge
    /// vertices (recomputed bit for bit as written), normal the mean of theirs, normalised.
    fn centroid(&self, cube: [usize; 3], edges: &[u8]) -> ([f32; 3], [f32; 3]) {
        let mut p = [0f32; 3];
        let mut nrm = [0f32; 3];
        for &e in edges {
            let (a, _) = edge_corners(e as usize);
            let p0 = [
                cube[0] + ((a >> 2) & 1),
                cube[1] + ((a >> 1) & 1),
                cube[2] + (a & 1),
            ];
            let (v, n) = self.ex.vertex_data(p0, e as usize / 4);
            for k in 0..3 {
                p[k] += v[k];
                nrm[k] += n[k];
            }
        }
        let inv = 1.0 / edges.len() as f32;
        p.iter_mut().for_each(|c| *c *= inv);
        (p, unit(nrm))
    }
}

impl<T: Sample> Extractor<'_, T> {
    /// Cube layers `l0..l1` (data planes) into one mesh, in parallel, vertex ids from `id0`
    /// on. `seam`: the id of the first x/y-edge vertex of plane `l0` when an earlier call made
    /// those vertices (they are then referenced, not repeated). Returns the mesh and the id of
    /// the first x/y-edge vertex of plane `l1`, and whether the layers held missing
    /// (non-finite) samples. Vertex order: the x/y-edge vertices of plane
    /// `l0` (without `seam`), then per layer the x/y-edge vertices of its top plane, its
    /// z-edge vertices and its centroids: the order of [`Extractor::slab`].
    fn sweep(
        &self,
        l0: usize,
        l1: usize,
        seam: Option<usize>,
        id0: usize,
    ) -> Result<(Mesh, usize, bool), String> {
        let (ny, nx) = (self.vol.ny, self.vol.nx);
        let (np, nl) = (l1 - l0 + 1, l1 - l0);
        let rw = nx.div_ceil(64);
        let xvalid: Vec<u64> = (0..rw)
            .map(|w| {
                let valid = (nx - 1).saturating_sub(w * 64).min(64);
                if valid == 64 {
                    u64::MAX
                } else {
                    (1u64 << valid) - 1
                }
            })
            .collect();
        // Pass 1: classify, and count x- and y-edge crossings per row.
        let mut words = vec![0u64; np * ny * rw];
        let mut xcnt = vec![0u32; np * ny];
        let mut ycnt = vec![0u32; np * ny];
        let plane = ny * nx;
        let non_finite = std::sync::atomic::AtomicBool::new(false);
        words
            .par_chunks_mut(ny * rw)
            .zip(xcnt.par_chunks_mut(ny))
            .zip(ycnt.par_chunks_mut(ny))
            .enumerate()
            .for_each(|(q, ((bw, xc), yc))| {
                let data = &self.vol.data[(l0 + q) * plane..(l0 + q + 1) * plane];
                let mut finite = true;
                for (row, out) in data.chunks_exact(nx).zip(bw.chunks_exact_mut(rw)) {
                    finite &= mask_row(row, self.level, out);
                }
                if !finite {
                    non_finite.store(true, std::sync::atomic::Ordering::Relaxed);
                }
                for y in 0..ny {
                    let r = &bw[y * rw..(y + 1) * rw];
                    xc[y] = (0..rw)
                        .map(|w| {
                            let hi = r.get(w + 1).map_or(0, |n| n << 63);
                            ((r[w] ^ ((r[w] >> 1) | hi)) & xvalid[w]).count_ones()
                        })
                        .sum();
                    if y + 1 < ny {
                        let r1 = &bw[(y + 1) * rw..(y + 2) * rw];
                        yc[y] = r.iter().zip(r1).map(|(a, b)| (a ^ b).count_ones()).sum();
                    }
                }
            });
        // Non-finite samples are missing data: edges with a non-finite end carry no vertex and
        // cubes with a non-finite corner no triangles, so the surface stops at the cubes next
        // to them (open there). The sweep's planes then also get finiteness bits, and the
        // crossing counts are taken again with them.
        let finite = non_finite.into_inner().then(|| {
            let mut f = vec![0u64; np * ny * rw];
            f.par_chunks_mut(ny * rw).enumerate().for_each(|(q, fw)| {
                let data = &self.vol.data[(l0 + q) * plane..(l0 + q + 1) * plane];
                for (row, out) in data.chunks_exact(nx).zip(fw.chunks_exact_mut(rw)) {
                    finite_row(row, out);
                }
            });
            f
        });
        let missing = finite.is_some();
        let sweep = Sweep {
            ex: self,
            bits: Bits {
                words,
                ny,
                rw,
                xvalid,
                finite,
            },
            l0,
        };
        if missing {
            let bits = &sweep.bits;
            xcnt.par_chunks_mut(ny)
                .zip(ycnt.par_chunks_mut(ny))
                .enumerate()
                .for_each(|(q, (xc, yc))| {
                    for y in 0..ny {
                        xc[y] = (0..rw).map(|w| bits.xcross(q, y, w).count_ones()).sum();
                        if y + 1 < ny {
                            yc[y] = (0..rw)
                                .map(|w| bits.cross((q, y), (q, y + 1), w).count_ones())
                                .sum();
                        }
                    }
                });
        }
        // Pass 2: z-edge crossings per row, centroids and triangles per layer.
        let mut zcnt = vec![0u32; nl * ny];
        let mut layer = vec![LayerCounts::default(); nl];
        zcnt.par_chunks_mut(ny)
            .zip(layer.par_iter_mut())
            .enumerate()
            .for_each(|(li, (zc, lc))| {
                for (y, n) in zc.iter_mut().enumerate() {
                    *n = (0..rw)
                        .map(|w| sweep.bits.cross((li, y), (li + 1, y), w).count_ones())
                        .sum();
                }
                *lc = sweep.layer_cubes(li, None);
            });
        // Ids: every row's first vertex, in output order.
        let mut ids = Ids {
            xbase: vec![0; np * ny],
            ybase: vec![0; np * ny],
            zbase: vec![0; nl * ny],
        };
        let plane_ids = |ids: &mut Ids, q: usize, mut at: usize| -> usize {
            for y in 0..ny {
                ids.xbase[q * ny + y] = at as u32;
                at += xcnt[q * ny + y] as usize;
                ids.ybase[q * ny + y] = at as u32;
                at += ycnt[q * ny + y] as usize;
            }
            at
        };
        let mut at = id0;
        let first_len = match seam {
            Some(s) => {
                plane_ids(&mut ids, 0, s);
                0
            }
            None => {
                at = plane_ids(&mut ids, 0, at);
                at - id0
            }
        };
        // Per layer: (vertices, centroid offset within them, first centroid id).
        let mut spans = Vec::with_capacity(nl);
        for li in 0..nl {
            let start = at;
            at = plane_ids(&mut ids, li + 1, at);
            for y in 0..ny {
                ids.zbase[li * ny + y] = at as u32;
                at += zcnt[li * ny + y] as usize;
            }
            let cent_id = at;
            at += layer[li].centroids;
            spans.push((at - start, cent_id - start, cent_id));
        }
        if at > NONE as usize {
            return Err(format!(
                "{at} vertices: more than 32-bit vertex ids can index"
            ));
        }
        let top = ids.xbase[nl * ny] as usize;
        // Pass 3: every vertex and face into place.
        let nv = at - id0;
        let nf: usize = layer.iter().map(|l| l.triangles).sum();
        let mut mesh = Mesh {
            vertices: vec![[0f32; 3]; nv],
            normals: vec![[0f32; 3]; nv],
            faces: vec![[0u32; 3]; nf],
            edge_keys: Vec::new(),
        };
        let mut jobs = Vec::with_capacity(nl + 1);
        let (verts, vrest) = mesh.vertices.split_at_mut(first_len);
        let (normals, nrest) = mesh.normals.split_at_mut(first_len);
        jobs.push(Job::FirstPlane { verts, normals });
        let (mut vrest, mut nrest, mut frest) = (vrest, nrest, &mut mesh.faces[..]);
        for (li, &(len, _, _)) in spans.iter().enumerate() {
            let (verts, v) = vrest.split_at_mut(len);
            let (normals, n) = nrest.split_at_mut(len);
            let (faces, f) = frest.split_at_mut(layer[li].triangles);
            (vrest, nrest, frest) = (v, n, f);
            jobs.push(Job::Layer {
                li,
                verts,
                normals,
                faces,
            });
        }
        jobs.into_par_iter().for_each(|job| match job {
            Job::FirstPlane { verts, normals } => {
                if !verts.is_empty() {
                    let end = sweep.emit_plane(0, verts, normals, 0);
                    debug_assert_eq!(end, verts.len());
                }
            }
            Job::Layer {
                li,
                verts,
                normals,
                faces,
            } => {
                let k = sweep.emit_plane(li + 1, verts, normals, 0);
                let k = sweep.emit_z(li, verts, normals, k);
                let (_, cent_at, cent_id) = spans[li];
                debug_assert_eq!(k, cent_at);
                let counts = sweep.layer_cubes(
                    li,
                    Some(CubeOut {
                        ids: &ids,
                        cent_at,
                        cent_id: cent_id as u32,
                        verts,
                        normals,
                        faces,
                    }),
                );
                debug_assert_eq!(counts.triangles, layer[li].triangles);
            }
        });
        Ok((mesh, top, missing))
    }
}

/// Extracts the isosurface at `level` from the C-order volume `data` of `shape = (nz, ny, nx)`,
/// with voxel `spacing` given as (x, y, z). Runs on rayon's pool, one slab of planes per task;
/// the output does not depend on the thread count. Every vertex is used by a face (where
/// samples are missing, the ones left unused are dropped).
pub fn volume_to_mesh<T: Sample>(
    data: &[T],
    shape: [usize; 3],
    level: f32,
    spacing: [f32; 3],
) -> Result<Mesh, String> {
    let mut stream = MeshStream::new(level, spacing)?;
    let nz = shape[0];
    let mut mesh = stream.push(data, shape, 0, 0..nz.saturating_sub(1))?;
    if stream.saw_missing() {
        mesh.drop_unreferenced();
    }
    Ok(mesh)
}

/// Marching cubes over one small block on the calling thread, with [`Mesh::edge_keys`] (block
/// coordinates) so that blocks extracted apart can be welded by their shared edges. Normals use
/// one-sided differences on the block's faces. `shape = (nz, ny, nx)`, `spacing` (x, y, z).
pub fn block_to_mesh<T: Sample>(
    data: &[T],
    shape: [usize; 3],
    level: f32,
    spacing: [f32; 3],
) -> Result<Mesh, String> {
    let cells = shape.map(|n| (0, n.saturating_sub(1)));
    block_cells_to_mesh(data, shape, cells, level, spacing)
}

/// [`block_to_mesh`] for the cubes `cells[a] = [lo, hi)` (z, y, x) of the block only: the
/// samples around them are halo, so normals on the cells' faces use central differences like
/// the whole field's. Vertices on halo edges no face uses may be returned; callers drop them.
pub fn block_cells_to_mesh<T: Sample>(
    data: &[T],
    shape: [usize; 3],
    cells: [(usize, usize); 3],
    level: f32,
    spacing: [f32; 3],
) -> Result<Mesh, String> {
    let [nz, ny, nx] = shape;
    if cells
        .iter()
        .zip(&shape)
        .any(|(&(lo, hi), &n)| lo > hi || hi > n.saturating_sub(1))
    {
        return Err(format!(
            "cells {cells:?} leave the block of shape {shape:?}"
        ));
    }
    if cells.iter().any(|&(lo, hi)| lo == hi) {
        return Ok(Mesh::default());
    }
    if data.len() != nz * ny * nx {
        return Err(format!(
            "block has {} values, shape {shape:?} needs {}",
            data.len(),
            nz * ny * nx
        ));
    }
    if shape.iter().any(|&n| n > 1 << EDGE_KEY_BITS) {
        return Err(format!(
            "block shape {shape:?} exceeds {} samples per axis (edge keys)",
            1u64 << EDGE_KEY_BITS
        ));
    }
    if nz < 2 || ny < 2 || nx < 2 || level.is_nan() {
        return Ok(Mesh::default());
    }
    // Missing (non-finite) samples anywhere in the block, halo included (its samples feed the
    // normals): the sweep then masks edges and cubes that touch them.
    let missing = !T::ALWAYS_FINITE && data.iter().any(|v| !v.value().is_finite());
    let ex = Extractor {
        vol: Volume { data, nz, ny, nx },
        level,
        spacing,
        z_offset: 0,
        record_keys: true,
        cells_y: cells[1],
        cells_x: cells[2],
    };
    Ok(ex.block_sweep(cells[0].0, cells[0].1, missing))
}

/// Marching cubes over a volume that arrives in slabs of planes (along its first axis), in
/// order, welded across slabs: each [`MeshStream::push`] returns the new vertices of that slab
/// and faces indexing the vertices of *all* batches so far (concatenating the batches' vertices
/// gives the mesh the whole volume would). Memory is one slab.
#[derive(Debug)]
pub struct MeshStream {
    level: f32,
    spacing: [f32; 3],
    /// Vertices emitted so far.
    emitted: usize,
    /// Global index of the last plane done and the id of its first x/y-edge vertex (its
    /// x/y-edge vertices are numbered in row order from there).
    seam: Option<(usize, usize)>,
    /// Whether a slab held missing (non-finite) samples: only then can a vertex go unused.
    saw_missing: bool,
}

impl MeshStream {
    pub fn new(level: f32, spacing: [f32; 3]) -> Result<MeshStream, String> {
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(format!("spacing {spacing:?} must be positive and finite"));
        }
        Ok(MeshStream {
            level,
            spacing,
            emitted: 0,
            seam: None,
            saw_missing: false,
        })
    }

    /// Whether any slab so far held missing (non-finite) samples, next to which vertices may
    /// be left that no face uses (an edge whose cubes all touch a missing sample).
    pub fn saw_missing(&self) -> bool {
        self.saw_missing
    }

    /// Vertices emitted so far.
    pub fn num_vertices(&self) -> usize {
        self.emitted
    }

    /// `data` holds planes `first_plane .. first_plane + shape[0]` of the volume (include one
    /// plane of halo on each side where the volume has one, for central-difference normals);
    /// `layers` are the global cube layers to extract (layer z spans planes z and z+1), and
    /// must continue where the previous push stopped.
    pub fn push<T: Sample>(
        &mut self,
        data: &[T],
        shape: [usize; 3],
        first_plane: usize,
        layers: std::ops::Range<usize>,
    ) -> Result<Mesh, String> {
        let [nz, ny, nx] = shape;
        if data.len() != nz * ny * nx {
            return Err(format!(
                "volume has {} values, shape {shape:?} needs {}",
                data.len(),
                nz * ny * nx
            ));
        }
        if layers.is_empty() || ny < 2 || nx < 2 || self.level.is_nan() {
            return Ok(Mesh::default());
        }
        if layers.start < first_plane || layers.end + 1 > first_plane + nz {
            return Err(format!("layers {layers:?} need planes the slab at {first_plane} of {nz} planes does not hold"));
        }
        if let Some((plane, _)) = &self.seam {
            if *plane != layers.start {
                return Err(format!(
                    "slabs must arrive in order: expected layer {plane}, got {}",
                    layers.start
                ));
            }
        }
        let ex = Extractor {
            vol: Volume { data, nz, ny, nx },
            level: self.level,
            spacing: self.spacing,
            z_offset: first_plane,
            record_keys: false,
            cells_y: (0, ny - 1),
            cells_x: (0, nx - 1),
        };
        let (l0, l1) = (layers.start - first_plane, layers.end - first_plane);
        let seam = self.seam.map(|(_, id)| id);
        let (mesh, top, missing) = ex.sweep(l0, l1, seam, self.emitted)?;
        self.saw_missing |= missing;
        self.seam = Some((layers.end, top));
        self.emitted += mesh.vertices.len();
        Ok(mesh)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn sphere(n: usize, inside_high: bool) -> Vec<f32> {
        let c = (n as f32 - 1.0) / 2.0;
        let mut v = Vec::with_capacity(n * n * n);
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let d =
                        ((x as f32 - c).powi(2) + (y as f32 - c).powi(2) + (z as f32 - c).powi(2))
                            .sqrt();
                    v.push(if inside_high { -d } else { d });
                }
            }
        }
        v
    }

    fn area_and_volume(m: &Mesh) -> (f64, f64) {
        let (mut area, mut vol) = (0.0f64, 0.0f64);
        for f in &m.faces {
            let [a, b, c] = f.map(|i| m.vertices[i as usize].map(f64::from));
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let w = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let cr = [
                u[1] * w[2] - u[2] * w[1],
                u[2] * w[0] - u[0] * w[2],
                u[0] * w[1] - u[1] * w[0],
            ];
            area += 0.5 * (cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]).sqrt();
            vol += (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]))
                / 6.0;
        }
        (area, vol)
    }

    fn assert_watertight(m: &Mesh) {
        let mut edges: HashMap<(u32, u32), (u32, u32)> = HashMap::new();
        for f in &m.faces {
            for i in 0..3 {
                let (a, b) = (f[i], f[(i + 1) % 3]);
                let e = edges.entry((a.min(b), a.max(b))).or_default();
                if a < b {
                    e.0 += 1;
                } else {
                    e.1 += 1;
                }
            }
        }
        for (k, (fwd, back)) in edges {
            assert_eq!(
                (fwd, back),
                (1, 1),
                "edge {k:?} used {fwd} times forward, {back} backward"
            );
        }
    }

    #[test]
    fn sphere_area_volume_watertight_and_outward() {
        let n = 64;
        let r = 25.0f64;
        let m = volume_to_mesh(&sphere(n, true), [n, n, n], -r as f32, [1.0; 3]).unwrap();
        assert_watertight(&m);
        let (area, vol) = area_and_volume(&m);
        let (a_ref, v_ref) = (
            4.0 * std::f64::consts::PI * r * r,
            4.0 / 3.0 * std::f64::consts::PI * r.powi(3),
        );
        assert!(
            (area - a_ref).abs() / a_ref < 0.01,
            "area {area} vs {a_ref}"
        );
        // Faces wind so their normals point out of the region above the level.
        assert!(
            (vol - v_ref).abs() / v_ref < 0.01,
            "volume {vol} vs {v_ref}"
        );
        // Vertex normals agree with the winding: outward on this sphere.
        let c = (n as f32 - 1.0) / 2.0;
        for (p, nrm) in m.vertices.iter().zip(&m.normals) {
            let d = [p[0] - c, p[1] - c, p[2] - c];
            assert!(
                d[0] * nrm[0] + d[1] * nrm[1] + d[2] * nrm[2]
                    > 0.9 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
            );
        }
    }

    /// Normals are unit vectors whatever the data's scale: gradients of values around 1e20
    /// (or 1e-20) have squared lengths beyond f32, and came out zero.
    #[test]
    fn normals_are_unit_at_any_scale() {
        let n = 10;
        for scale in [1e-20f32, 1.0, 1e20, 1e35] {
            let v: Vec<f32> = (0..n * n * n)
                .map(|i| ((i % n) as f32 + 0.3 * ((i / n) % n) as f32) * scale)
                .collect();
            let m = volume_to_mesh(&v, [n, n, n], 4.5 * scale, [1.0; 3]).unwrap();
            assert!(!m.normals.is_empty());
            for nrm in &m.normals {
                let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
                assert!((len - 1.0).abs() < 1e-5, "scale {scale}: |n| = {len}");
            }
        }
        assert_eq!(unit([0.0; 3]), [0.0; 3]);
        let u = unit([3e30, 0.0, -4e30]);
        assert!((u[0] - 0.6).abs() < 1e-6 && u[1] == 0.0 && (u[2] + 0.8).abs() < 1e-6);
    }

    #[test]
    fn welded_and_deterministic_across_slabs() {
        let n = 40; // 39 layers: three slabs of 16
        let m = volume_to_mesh(&sphere(n, false), [n, n, n], 15.0, [1.0; 3]).unwrap();
        assert_watertight(&m);
        // Welding: every vertex is used, none duplicated.
        let mut seen = std::collections::HashSet::new();
        for v in &m.vertices {
            assert!(seen.insert(v.map(f32::to_bits)), "duplicate vertex {v:?}");
        }
        let again = volume_to_mesh(&sphere(n, false), [n, n, n], 15.0, [1.0; 3]).unwrap();
        assert_eq!(m, again);
    }

    #[test]
    fn random_fields_are_always_watertight_away_from_the_border() {
        let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
            cases: 32,
            ..Default::default()
        });
        runner
            .run(
                &(proptest::collection::vec(0u8..4, 7 * 7 * 7), 0u8..3),
                |(vals, level)| {
                    // Pad with a border of zeros so the surface closes inside the volume.
                    let n = 9;
                    let mut v = vec![0u8; n * n * n];
                    for z in 0..7 {
                        for y in 0..7 {
                            for x in 0..7 {
                                v[((z + 1) * n + y + 1) * n + x + 1] = vals[(z * 7 + y) * 7 + x];
                            }
                        }
                    }
                    let m =
                        volume_to_mesh(&v, [n, n, n], f32::from(level) + 0.5, [1.0; 3]).unwrap();
                    assert_watertight(&m);
                    Ok(())
                },
            )
            .unwrap();
    }

    #[test]
    fn streaming_in_slabs_gives_the_same_mesh() {
        let n = 37;
        let vol = sphere(n, true);
        let whole = volume_to_mesh(&vol, [n, n, n], -12.5, [1.0, 2.0, 0.5]).unwrap();
        let plane = n * n;
        let mut stream = MeshStream::new(-12.5, [1.0, 2.0, 0.5]).unwrap();
        let mut got = Mesh::default();
        let mut layer = 0;
        for step in [5usize, 1, 9, 30] {
            let end = (layer + step).min(n - 1);
            if layer >= end {
                break;
            }
            // planes with one of halo on each side where the volume has them
            let p0 = layer.saturating_sub(1);
            let p1 = (end + 2).min(n);
            let part = stream
                .push(
                    &vol[p0 * plane..p1 * plane],
                    [p1 - p0, n, n],
                    p0,
                    layer..end,
                )
                .unwrap();
            got.vertices.extend(part.vertices);
            got.normals.extend(part.normals);
            got.faces.extend(part.faces);
            layer = end;
        }
        assert_eq!(got, whole);
        assert!(
            stream.push(&vol[..2 * plane], [2, n, n], 0, 0..1).is_err(),
            "out of order"
        );
    }

    /// The cube-at-a-time reference path over the whole volume (what `block_to_mesh` runs).
    /// The cube-at-a-time path over `cells` of a block (with edge keys when `keys`).
    fn slab_of<T: Sample>(
        data: &[T],
        shape: [usize; 3],
        cells: [(usize, usize); 3],
        level: f32,
        spacing: [f32; 3],
        keys: bool,
    ) -> Mesh {
        let [nz, ny, nx] = shape;
        let ex = Extractor {
            vol: Volume { data, nz, ny, nx },
            level,
            spacing,
            z_offset: 0,
            record_keys: keys,
            cells_y: cells[1],
            cells_x: cells[2],
        };
        ex.slab(cells[0].0, cells[0].1)
    }

    fn reference<T: Sample>(data: &[T], shape: [usize; 3], level: f32, spacing: [f32; 3]) -> Mesh {
        slab_of(
            data,
            shape,
            shape.map(|n| (0, n - 1)),
            level,
            spacing,
            false,
        )
    }

    #[test]
    fn block_sweep_matches_the_cube_at_a_time_path_exactly() {
        // Whole blocks and sub-boxes of cells (the rest halo), widths around word boundaries,
        // with edge keys: vertices, normals, keys and faces equal in the same order.
        let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
            cases: 96,
            ..Default::default()
        });
        let shapes = [
            [5usize, 7, 3],
            [6, 9, 64],
            [7, 6, 65],
            [5, 8, 131],
            [4, 3, 70],
        ];
        runner
            .run(
                &(
                    0..shapes.len(),
                    proptest::collection::vec(0u8..5, 5 * 8 * 131),
                    0u8..4,
                    proptest::collection::vec(0.0f64..1.0, 6),
                ),
                |(si, vals, level, cuts)| {
                    let shape = shapes[si];
                    let data = &vals[..shape.iter().product::<usize>()];
                    let cells: [(usize, usize); 3] = std::array::from_fn(|a| {
                        let n = shape[a] - 1;
                        let (p, q) = (
                            (cuts[2 * a] * n as f64) as usize,
                            (cuts[2 * a + 1] * n as f64) as usize,
                        );
                        (p.min(q), p.max(q).max(p.min(q) + 1).min(n))
                    });
                    let lv = f32::from(level) + 0.5;
                    let got = block_cells_to_mesh(data, shape, cells, lv, [1.0, 0.5, 2.0]).unwrap();
                    let want = slab_of(data, shape, cells, lv, [1.0, 0.5, 2.0], true);
                    assert_eq!(got, want, "{shape:?} {cells:?} {lv}");
                    Ok(())
                },
            )
            .unwrap();
        for shape in [[9usize, 11, 63], [12, 9, 130]] {
            let v = wavy(shape);
            for level in [0.0f32, 0.35, -0.6] {
                let cells = [(1, shape[0] - 3), (2, shape[1] - 2), (1, shape[2] - 4)];
                let got = block_cells_to_mesh(&v, shape, cells, level, [1.0; 3]).unwrap();
                assert!(!got.faces.is_empty());
                assert_eq!(got, slab_of(&v, shape, cells, level, [1.0; 3], true));
            }
        }
    }

    /// A smooth field with many saddles (ambiguous faces and centre loops).
    fn wavy(shape: [usize; 3]) -> Vec<f32> {
        let [nz, ny, nx] = shape;
        let mut v = Vec::with_capacity(nz * ny * nx);
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let (fx, fy, fz) = (x as f32 * 0.9, y as f32 * 1.3, z as f32 * 0.7);
                    v.push(fx.sin() * fy.cos() + (fz + 0.3 * fx).sin() * 0.8);
                }
            }
        }
        v
    }

    #[test]
    fn sweep_matches_the_cube_at_a_time_path_exactly() {
        // Widths around word boundaries (64 samples per mask word).
        for shape in [
            [5, 7, 3],
            [9, 11, 63],
            [6, 5, 64],
            [7, 6, 65],
            [12, 9, 130],
            [3, 2, 2],
        ] {
            let v = wavy(shape);
            for level in [0.0f32, 0.35, -0.6] {
                let got = volume_to_mesh(&v, shape, level, [1.0, 0.5, 2.0]).unwrap();
                assert_eq!(
                    got,
                    reference(&v, shape, level, [1.0, 0.5, 2.0]),
                    "{shape:?} {level}"
                );
            }
        }
        let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
            cases: 48,
            ..Default::default()
        });
        runner
            .run(
                &(proptest::collection::vec(0u8..4, 6 * 9 * 70), 0u8..3),
                |(vals, level)| {
                    let shape = [6, 9, 70];
                    let lv = f32::from(level) + 0.5;
                    let got = volume_to_mesh(&vals, shape, lv, [1.0; 3]).unwrap();
                    assert!(got
                        .faces
                        .iter()
                        .flatten()
                        .all(|&i| (i as usize) < got.vertices.len()));
                    assert_eq!(got, reference(&vals, shape, lv, [1.0; 3]));
                    Ok(())
                },
            )
            .unwrap();
    }

    #[test]
    fn same_mesh_on_one_and_two_threads_and_watertight() {
        let n = 70;
        let vol = sphere(n, true);
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| volume_to_mesh(&vol, [n, n, n], -30.5, [1.0; 3]).unwrap())
        };
        let one = run(1);
        assert!(!one.faces.is_empty());
        assert_watertight(&one);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
        let w = wavy([40, 50, 70]);
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| volume_to_mesh(&w, [40, 50, 70], 0.1, [1.0; 3]).unwrap())
        };
        assert_eq!(run(1), run(2));
    }

    #[test]
    fn anisotropic_spacing_scales_coordinates_and_bad_input_is_refused() {
        let n = 20;
        let m = volume_to_mesh(&sphere(n, true), [n, n, n], -6.0, [2.0, 1.0, 0.5]).unwrap();
        let max_x = m.vertices.iter().map(|v| v[0]).fold(f32::MIN, f32::max);
        let max_z = m.vertices.iter().map(|v| v[2]).fold(f32::MIN, f32::max);
        assert!(max_x > 2.0 * 14.0 && max_z < 0.5 * 16.0);
        assert!(volume_to_mesh(&[0u8; 7], [2, 2, 2], 0.5, [1.0; 3]).is_err());
        assert!(volume_to_mesh(&[0u8; 8], [2, 2, 2], 0.5, [0.0, 1.0, 1.0]).is_err());
        assert!(volume_to_mesh(&[0u8; 8], [2, 2, 2], 5.0, [1.0; 3])
            .unwrap()
            .faces
            .is_empty());
    }

    #[test]
    fn edge_keys_round_trip_and_name_the_vertex_edge() {
        let max = (1u64 << EDGE_KEY_BITS) - 1;
        for (z, y, x, a) in [(0, 0, 0, 0), (1, 2, 3, 2), (max, 0, max, 1), (5, max, 7, 0)] {
            assert_eq!(edge_of_key(edge_key(z, y, x, a)), (z, y, x, a));
            assert_ne!(edge_key(z, y, x, a), CUBE_PRIVATE);
        }
        // Every vertex of a block lies on the edge its key names: at its lower end plus the
        // crossing's fraction along the edge's axis.
        let n = 12;
        let m = block_to_mesh(&sphere(n, true), [n, n, n], -6.0, [1.0; 3]).unwrap();
        assert!(!m.vertices.is_empty());
        for (v, &k) in m.vertices.iter().zip(&m.edge_keys) {
            if k == CUBE_PRIVATE {
                continue;
            }
            let (z, y, x, a) = edge_of_key(k);
            let lower = [x as f32, y as f32, z as f32];
            for i in 0..3 {
                let d = v[i] - lower[i];
                if i == a as usize {
                    assert!((0.0..=1.0).contains(&d), "{v:?} off edge {k}");
                } else {
                    assert_eq!(d, 0.0, "{v:?} off edge {k}");
                }
            }
        }
        assert!(block_to_mesh(&[0u8; 8], [2, 2, 2], 0.5, [1.0; 3]).is_ok());
    }

    /// The triangles of `m` as sorted corner triples (positions to 1e-4), with the cube
    /// (z, y, x) each lies in (its centroid's cell; unit spacing).
    fn triangles_by_cube(m: &Mesh) -> Vec<([usize; 3], [[i64; 3]; 3])> {
        let key = |v: [f32; 3]| v.map(|c| (c * 1e4).round() as i64);
        let mut out: Vec<_> = m
            .faces
            .iter()
            .map(|f| {
                let p = f.map(|i| m.vertices[i as usize]);
                let c = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a]) / 3.0);
                let mut t = p.map(key);
                t.sort_unstable();
                ([c[2] as usize, c[1] as usize, c[0] as usize], t)
            })
            .collect();
        out.sort_unstable();
        out
    }

    /// Next to a missing sample an edge may keep its vertex while every cube around it loses
    /// its triangles: the whole-volume mesh drops such vertices (the streamed batches keep
    /// them, their ids being shared), and the triangles are the same either way.
    #[test]
    fn whole_volume_meshes_have_no_unused_vertices() {
        const LEVEL: f32 = 6.03;
        let n = 20;
        let mut v: Vec<f32> = (0..n * n * n)
            .map(|i| {
                let (z, y, x) = (i / (n * n), (i / n) % n, i % n);
                let d = |c: usize| c as f32 - 10.0;
                (d(x) * d(x) + d(y) * d(y) + d(z) * d(z)).sqrt()
            })
            .collect();
        // Two missing patches a sample apart (x = 4 and 6, z and y in 7..14): the x-edges
        // between them cross the sphere, and every cube around them touches a patch.
        for z in 7..14 {
            for y in 7..14 {
                v[(z * n + y) * n + 4] = f32::NAN;
                v[(z * n + y) * n + 6] = f32::NAN;
            }
        }
        let whole = volume_to_mesh(&v, [n, n, n], LEVEL, [1.0; 3]).unwrap();
        let mut used = vec![false; whole.vertices.len()];
        whole
            .faces
            .iter()
            .flatten()
            .for_each(|&i| used[i as usize] = true);
        assert!(used.iter().all(|&u| u), "an unused vertex");
        let mut stream = MeshStream::new(LEVEL, [1.0; 3]).unwrap();
        let mut streamed = stream.push(&v, [n, n, n], 0, 0..n - 1).unwrap();
        assert!(stream.saw_missing());
        assert!(
            streamed.vertices.len() > whole.vertices.len(),
            "the case must leave vertices unused"
        );
        assert_eq!(triangles_by_cube(&streamed), triangles_by_cube(&whole));
        streamed.drop_unreferenced();
        assert_eq!(streamed, whole);
        // A finite field has none to drop, and says so.
        let finite: Vec<f32> = v
            .iter()
            .map(|x| if x.is_nan() { 4.0 } else { *x })
            .collect();
        let mut s2 = MeshStream::new(LEVEL, [1.0; 3]).unwrap();
        let m = s2.push(&finite, [n, n, n], 0, 0..n - 1).unwrap();
        assert!(!s2.saw_missing());
        let mut dropped = m.clone();
        dropped.drop_unreferenced();
        assert_eq!(dropped, m);
    }

    /// Non-finite samples are missing data: the mesh is the finite field's without the
    /// triangles of cubes with a missing corner, no vertex or normal is non-finite, and no
    /// vertex goes unused where whole meshes are returned; every path agrees.
    #[test]
    fn missing_samples_leave_out_the_cubes_that_touch_them() {
        const LEVEL: f32 = -7.0;
        let n = 20;
        let full = sphere(n, true);
        let mut v = full.clone();
        let idx = |z: usize, y: usize, x: usize| (z * n + y) * n + x;
        // A hole through the shell, a lone sample inside, an infinity on the border.
        for z in 8..12 {
            for y in 0..6 {
                v[idx(z, y, 9)] = f32::NAN;
            }
        }
        v[idx(10, 10, 3)] = f32::NAN;
        v[idx(0, 9, 9)] = f32::INFINITY;
        let missing = |z: usize, y: usize, x: usize| !v[idx(z, y, x)].is_finite();
        let cube_missing = |[z, y, x]: [usize; 3]| {
            (0..8).any(|c| missing(z + (c >> 2), y + ((c >> 1) & 1), x + (c & 1)))
        };
        let reference: Vec<_> =
            triangles_by_cube(&volume_to_mesh(&full, [n, n, n], LEVEL, [1.0; 3]).unwrap())
                .into_iter()
                .filter(|(cube, _)| !cube_missing(*cube))
                .collect();
        assert!(reference.len() > 1000);
        let whole = volume_to_mesh(&v, [n, n, n], LEVEL, [1.0; 3]).unwrap();
        let block = block_to_mesh(&v, [n, n, n], LEVEL, [1.0; 3]).unwrap();
        let mut stream = MeshStream::new(LEVEL, [1.0; 3]).unwrap();
        let mut streamed = Mesh::default();
        for (z0, z1) in [(0, 7), (7, 13), (13, n - 1)] {
            let part = stream
                .push(&v[z0 * n * n..], [n - z0, n, n], z0, z0..z1)
                .unwrap();
            streamed.vertices.extend(part.vertices);
            streamed.normals.extend(part.normals);
            streamed.faces.extend(part.faces);
        }
        for (name, m) in [
            ("whole", &whole),
            ("block", &block),
            ("streamed", &streamed),
        ] {
            assert_eq!(triangles_by_cube(m), reference, "{name}");
            assert!(
                m.vertices
                    .iter()
                    .chain(&m.normals)
                    .flatten()
                    .all(|c| c.is_finite()),
                "{name}: non-finite vertex or normal"
            );
            let unit = m.normals.iter().all(|q| {
                let l = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
                (l - 1.0).abs() < 1e-4
            });
            assert!(unit, "{name}: normals not unit length");
        }
        // Normals away from the missing samples are the finite field's.
        let finite_mesh = volume_to_mesh(&full, [n, n, n], LEVEL, [1.0; 3]).unwrap();
        let far = |p: [f32; 3]| p[1] > 9.0 && p[2] < 5.0; // y > 9, z < 5: two samples away
        let normal_at = |m: &Mesh, p: [f32; 3]| {
            m.vertices
                .iter()
                .position(|&q| q == p)
                .map(|i| m.normals[i])
        };
        let mut compared = 0;
        for &p in whole.vertices.iter().filter(|&&p| far(p)) {
            assert_eq!(normal_at(&whole, p), normal_at(&finite_mesh, p));
            compared += 1;
        }
        assert!(compared > 50);
        // f64 beyond f32's range becomes infinite, i.e. missing (the Python layer refuses it).
        let mut big: Vec<f64> = full.iter().map(|&x| f64::from(x)).collect();
        big[0] = 1e300;
        assert!(volume_to_mesh(&big, [n, n, n], LEVEL, [1.0; 3]).is_ok());
    }
}

//! Marching cubes over an in-memory volume: welded vertices (each edge crossing once), normals
//! from the field's gradient, slabs of planes extracted in parallel and stitched.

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
    /// Per vertex, only from [`block_to_mesh`]: the grid edge it lies on,
    /// `((z·ny + y)·nx + x)·3 + axis` (axis 0 = x, 1 = y, 2 = z; `(z, y, x)` the edge's lower
    /// end), or [`CUBE_PRIVATE`] for a vertex inside one cube. Empty otherwise.
    pub edge_keys: Vec<u64>,
}

/// [`Mesh::edge_keys`] entry of a vertex private to one cube (the centre of an ambiguous case).
pub const CUBE_PRIVATE: u64 = u64::MAX;

/// Values a volume may hold.
pub trait Sample: Copy + Send + Sync {
    fn value(self) -> f32;
}

macro_rules! sample {
    ($($t:ty),*) => { $(impl Sample for $t { #[inline] fn value(self) -> f32 { self as f32 } })* };
}
sample!(u8, u16, i16, f32, f64);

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
    let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
    if len > 0.0 {
        nrm.iter_mut().for_each(|c| *c /= len);
    }
    mesh.vertices.push(p);
    mesh.normals.push(nrm);
    if record_keys {
        mesh.edge_keys.push(CUBE_PRIVATE);
    }
    (mesh.vertices.len() - 1) as u32
}

/// One slab's output, with the vertices of its bottom and top planes' x/y edges for stitching.
struct SlabMesh {
    mesh: Mesh,
    /// (edge key in the plane, local vertex) for the slab's first plane.
    bottom: Vec<(u64, u32)>,
    /// The same for the plane after its last layer of cubes.
    top: Vec<(u64, u32)>,
}

const NONE: u32 = u32::MAX;

/// Eight mask bytes at `i` as one word (callers check `i + 8 <= len`).
#[inline]
fn word(m: &[u8], i: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&m[i..i + 8]);
    u64::from_le_bytes(b)
}

/// True when bytes `i..=i+8` of `row` are all equal (no x-crossing among them).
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
}

impl<T: Sample> Extractor<'_, T> {
    fn vertex(&self, mesh: &mut Mesh, p0: [usize; 3], axis: usize) -> u32 {
        // p0 is (z, y, x); the edge runs +1 along `axis` (0 = x, 1 = y, 2 = z).
        let mut p1 = p0;
        p1[2 - axis] += 1;
        let v0 = self.vol.at(p0[0], p0[1], p0[2]);
        let v1 = self.vol.at(p1[0], p1[1], p1[2]);
        let t = if v1 != v0 {
            ((self.level - v0) / (v1 - v0)).clamp(0.0, 1.0)
        } else {
            0.5
        };
        let mut pos = [p0[2] as f32, p0[1] as f32, (p0[0] + self.z_offset) as f32];
        pos[axis] += t;
        let g0 = self.vol.gradient(p0[0], p0[1], p0[2]);
        let g1 = self.vol.gradient(p1[0], p1[1], p1[2]);
        let mut n = [0f32; 3];
        for i in 0..3 {
            // Gradients in world units, then pointing toward lower values.
            n[i] = -((1.0 - t) * g0[i] + t * g1[i]) / self.spacing[i];
        }
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if len > 0.0 {
            n.iter_mut().for_each(|c| *c /= len);
        }
        mesh.vertices.push([
            pos[0] * self.spacing[0],
            pos[1] * self.spacing[1],
            pos[2] * self.spacing[2],
        ]);
        mesh.normals.push(n);
        if self.record_keys {
            let (ny, nx) = (self.vol.ny as u64, self.vol.nx as u64);
            let (z, y, x) = (p0[0] as u64, p0[1] as u64, p0[2] as u64);
            mesh.edge_keys
                .push(((z * ny + y) * nx + x) * 3 + axis as u64);
        }
        (mesh.vertices.len() - 1) as u32
    }

    /// Above-the-level flags of plane `z` into `out`, one byte per sample.
    fn mask(&self, z: usize, out: &mut [u8]) {
        let n = self.vol.ny * self.vol.nx;
        for (o, v) in out.iter_mut().zip(&self.vol.data[z * n..(z + 1) * n]) {
            *o = u8::from(v.value() > self.level);
        }
    }

    /// x/y-edge vertices of plane `z` (mask `m`) into `ex` (ny·(nx−1)) and `ey` ((ny−1)·nx).
    fn plane_edges(&self, mesh: &mut Mesh, z: usize, m: &[u8], ex: &mut [u32], ey: &mut [u32]) {
        let (ny, nx) = (self.vol.ny, self.vol.nx);
        // No reset: only crossing edges are ever looked up (the case table uses crossing edges
        // only), and those are all written here.
        for y in 0..ny {
            let row = &m[y * nx..(y + 1) * nx];
            let mut x = 0;
            while x < nx - 1 {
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
            if y + 1 < ny {
                let next = &m[(y + 1) * nx..(y + 2) * nx];
                let mut x = 0;
                while x < nx {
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

    fn slab(&self, z0: usize, z1: usize) -> SlabMesh {
        let (ny, nx) = (self.vol.ny, self.vol.nx);
        let mut mesh = Mesh::default();
        // Crossing x/y edges of a plane (from its mask: the id arrays are not reset between
        // layers, so entries of edges without a crossing hold stale ids).
        let keys = |m: &[u8], ex: &[u32], ey: &[u32]| -> Vec<(u64, u32)> {
            let mut out = Vec::new();
            for y in 0..ny {
                for x in 0..nx - 1 {
                    if m[y * nx + x] != m[y * nx + x + 1] {
                        out.push(((y * (nx - 1) + x) as u64, ex[y * (nx - 1) + x]));
                    }
                }
            }
            let off = ex.len() as u64;
            for y in 0..ny - 1 {
                for x in 0..nx {
                    if m[y * nx + x] != m[(y + 1) * nx + x] {
                        out.push((off + (y * nx + x) as u64, ey[y * nx + x]));
                    }
                }
            }
            out
        };
        // Rolling buffers, allocated once per slab.
        let (mut m0, mut m1) = (vec![0u8; ny * nx], vec![0u8; ny * nx]);
        let (mut ex0, mut ex1) = (vec![NONE; ny * (nx - 1)], vec![NONE; ny * (nx - 1)]);
        let (mut ey0, mut ey1) = (vec![NONE; (ny - 1) * nx], vec![NONE; (ny - 1) * nx]);
        let mut ez = vec![NONE; ny * nx];
        self.mask(z0, &mut m0);
        self.plane_edges(&mut mesh, z0, &m0, &mut ex0, &mut ey0);
        let bottom = keys(&m0, &ex0, &ey0);
        let tab = table();
        let mut top = Vec::new();
        for z in z0..z1 {
            if z == z0 + 1 {
                // Reserve for the whole slab from the first layer's output (avoids regrowing).
                let layers = z1 - z0;
                mesh.vertices.reserve(mesh.vertices.len() * layers * 5 / 4);
                mesh.normals
                    .reserve(mesh.vertices.capacity().saturating_sub(mesh.normals.len()));
                mesh.faces.reserve(mesh.faces.len() * layers * 5 / 4);
            }
            self.mask(z + 1, &mut m1);
            self.plane_edges(&mut mesh, z + 1, &m1, &mut ex1, &mut ey1);
            // Vertical edges of this layer.
            let mut i = 0;
            while i < ny * nx {
                if i + 8 <= ny * nx && word(&m0, i) == word(&m1, i) {
                    i += 8;
                    continue;
                }
                if m0[i] != m1[i] {
                    ez[i] = self.vertex(&mut mesh, [z, i / nx, i % nx], 2);
                }
                i += 1;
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
            for y in 0..ny - 1 {
                let (r00, r01) = (&m0[y * nx..(y + 1) * nx], &m0[(y + 1) * nx..(y + 2) * nx]);
                let (r10, r11) = (&m1[y * nx..(y + 1) * nx], &m1[(y + 1) * nx..(y + 2) * nx]);
                let mut x = 0;
                while x < nx - 1 {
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
            if z + 1 == z1 {
                top = keys(&m1, &ex1, &ey1);
            }
            std::mem::swap(&mut ex0, &mut ex1);
            std::mem::swap(&mut ey0, &mut ey1);
            std::mem::swap(&mut m0, &mut m1);
        }
        SlabMesh { mesh, bottom, top }
    }
}

/// Extracts the isosurface at `level` from the C-order volume `data` of `shape = (nz, ny, nx)`,
/// with voxel `spacing` given as (x, y, z). Runs on rayon's pool, one slab of planes per task;
/// the output does not depend on the thread count.
pub fn volume_to_mesh<T: Sample>(
    data: &[T],
    shape: [usize; 3],
    level: f32,
    spacing: [f32; 3],
) -> Result<Mesh, String> {
    let mut stream = MeshStream::new(level, spacing)?;
    let nz = shape[0];
    stream.push(data, shape, 0, 0..nz.saturating_sub(1))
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
    let [nz, ny, nx] = shape;
    if data.len() != nz * ny * nx {
        return Err(format!(
            "block has {} values, shape {shape:?} needs {}",
            data.len(),
            nz * ny * nx
        ));
    }
    if nz < 2 || ny < 2 || nx < 2 || level.is_nan() {
        return Ok(Mesh::default());
    }
    let ex = Extractor {
        vol: Volume { data, nz, ny, nx },
        level,
        spacing,
        z_offset: 0,
        record_keys: true,
    };
    Ok(ex.slab(0, nz - 1).mesh)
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
    /// Global plane index and x/y-edge vertices (edge key, global id) of the last plane done.
    seam: Option<(usize, Vec<(u64, u32)>)>,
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
        })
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
        };
        // Sub-slabs of a fixed height (independent of the thread count: reproducible output).
        let (l0, l1) = (layers.start - first_plane, layers.end - first_plane);
        let height = 16usize;
        let bounds: Vec<(usize, usize)> = (0..(l1 - l0).div_ceil(height))
            .map(|i| (l0 + i * height, (l0 + (i + 1) * height).min(l1)))
            .collect();
        let slabs: Vec<SlabMesh> = bounds.par_iter().map(|&(z0, z1)| ex.slab(z0, z1)).collect();
        // Stitch: a slab's bottom plane is the previous slab's top plane (or the previous push's
        // seam). A slab creates its bottom-plane vertices first (local ids 0..nb), so those are
        // dropped in favour of the earlier ones; its other vertices keep their order after a base.
        let seam_top: Option<Vec<(u64, u32)>> = self.seam.take().map(|(_, t)| t);
        let nb: Vec<usize> = slabs
            .iter()
            .enumerate()
            .map(|(i, sl)| {
                if i == 0 && seam_top.is_none() {
                    0
                } else {
                    sl.bottom.len()
                }
            })
            .collect();
        let mut base = vec![self.emitted; slabs.len()];
        for i in 1..slabs.len() {
            base[i] = base[i - 1] + slabs[i - 1].mesh.vertices.len() - nb[i - 1];
        }
        let remaps: Vec<Vec<u32>> = (0..slabs.len())
            .into_par_iter()
            .map(|i| {
                let sl = &slabs[i];
                let mut r: Vec<u32> = (0..sl.mesh.vertices.len())
                    .map(|v| (base[i] + v).wrapping_sub(nb[i]) as u32)
                    .collect();
                // Same plane, same rule: the same edges in the same key order.
                let below: Option<Vec<(u64, u32)>> = if i > 0 {
                    let prev = &slabs[i - 1];
                    Some(
                        prev.top
                            .iter()
                            .map(|&(k, v)| (k, (base[i - 1] + v as usize - nb[i - 1]) as u32))
                            .collect(),
                    )
                } else {
                    seam_top.clone()
                };
                if let Some(below) = below {
                    for (&(kb, vb), &(kt, vt)) in sl.bottom.iter().zip(&below) {
                        if kb == kt {
                            r[vb as usize] = vt;
                        }
                    }
                }
                r
            })
            .collect();
        let faces: Vec<Vec<[u32; 3]>> = slabs
            .par_iter()
            .zip(&remaps)
            .map(|(sl, r)| {
                sl.mesh
                    .faces
                    .iter()
                    .map(|f| [r[f[0] as usize], r[f[1] as usize], r[f[2] as usize]])
                    .collect()
            })
            .collect();
        let mut out = Mesh::default();
        for (i, sl) in slabs.iter().enumerate() {
            out.vertices.extend_from_slice(&sl.mesh.vertices[nb[i]..]);
            out.normals.extend_from_slice(&sl.mesh.normals[nb[i]..]);
        }
        out.faces = faces.concat();
        if let (Some(last), Some(r)) = (slabs.last(), remaps.last()) {
            self.seam = Some((
                layers.end,
                last.top.iter().map(|&(k, v)| (k, r[v as usize])).collect(),
            ));
        }
        self.emitted += out.vertices.len();
        Ok(out)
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
}

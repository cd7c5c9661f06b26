//! Stage 2: sampling kernels with early ray termination.
//!
//! Every kernel renders one [`TileWork`] into a premultiplied RGBA f32 tile buffer and must agree
//! with [`scalar`] (same sampling grid, same trilinear reconstruction, same table entry, same
//! compositing order) up to floating-point rounding. Kernels are picked at run time
//! ([`KernelKind::detect`]); no binary requires more than its baseline target.

#[cfg(target_arch = "x86_64")]
pub mod avx2;
#[cfg(target_arch = "x86_64")]
pub mod avx512;
#[cfg(target_arch = "x86_64")]
mod lanes;
pub mod scalar;

use crate::camera::{RayGen, WorldFromVoxel};
use crate::segment_lists::TileWork;
use crate::transfer_function::Table;
use crate::volume::Volume;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum KernelKind {
    Scalar,
    Avx2,
    Avx512,
}

impl KernelKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Scalar => "scalar",
            Self::Avx2 => "avx2",
            Self::Avx512 => "avx512",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "scalar" => Some(Self::Scalar),
            "avx2" => Some(Self::Avx2),
            "avx512" => Some(Self::Avx512),
            _ => None,
        }
    }

    /// Whether this CPU can run the kernel (and this build has it).
    pub fn available(self) -> bool {
        match self {
            Self::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => avx2::available(),
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => avx512::available(),
            #[cfg(not(target_arch = "x86_64"))]
            Self::Avx2 | Self::Avx512 => false,
        }
    }

    /// The fastest kernel this CPU runs.
    pub fn detect() -> Self {
        [Self::Avx512, Self::Avx2]
            .into_iter()
            .find(|k| k.available())
            .unwrap_or(Self::Scalar)
    }
}

/// Blinn–Phong with one headlight (light and viewer along the ray), two-sided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shading {
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
    pub shininess: f32,
}

impl Default for Shading {
    /// VTK's volume-property defaults, so side-by-side images match.
    fn default() -> Self {
        Self {
            ambient: 0.1,
            diffuse: 0.7,
            specular: 0.2,
            shininess: 10.0,
        }
    }
}

/// Everything a kernel needs for one frame.
#[derive(Debug, Clone, Copy)]
pub struct KernelCtx<'a> {
    pub volume: &'a Volume,
    pub table: &'a Table,
    pub rays: RayGen,
    pub world_from_voxel: WorldFromVoxel,
    /// Sample distance in world units.
    pub step: f64,
    /// Stop a ray once its opacity reaches this (> 1 disables early termination).
    pub termination: f32,
    /// log2 of the leaf edge in cells (refining looks samples' leaves up by shifting).
    pub leaf_shift: u32,
    pub leaf_dims: [u32; 3],
    pub shading: Option<Shading>,
    /// Exact leaf occupancy (1 bit per leaf, `x + lx * (y + ly * z)`): when set and the tile
    /// carries no hash tables, samples in empty leaves are skipped.
    pub leaf_bitmap: Option<&'a [u64]>,
    /// Set for volumes larger than memory: samples come from its resident bricks and `volume`
    /// carries only the dims. Every kernel reads paged volumes (through the page table).
    pub paged: Option<&'a crate::paged_volume::PagedVolume>,
}

/// Per-tile counters.
#[derive(Debug, Clone, Copy, Default)]
pub struct TileCounters {
    pub samples: u64,
    pub skipped_samples: u64,
    pub rays: u64,
    pub terminated_rays: u64,
}

/// A pixel ray in voxel space with its sample-index window inside the volume.
#[derive(Debug, Clone, Copy)]
pub struct PixelRay {
    pub origin: [f32; 3],
    pub dir: [f32; 3],
    /// First and last sample index inside the sample domain; `k_first > k_last` when it misses.
    pub k_first: u32,
    pub k_last: u32,
    pub dir_world: [f32; 3],
}

impl KernelCtx<'_> {
    pub fn pixel_ray(&self, px: usize, py: usize) -> PixelRay {
        let (o_w, d_w) = self.rays.ray_in_world(px as f64 + 0.5, py as f64 + 0.5);
        let o = self.world_from_voxel.voxel_from_world_point(o_w);
        let d = self.world_from_voxel.voxel_from_world_dir(d_w);
        let dims = self.volume.dims;
        let hi = [
            (dims[0] - 1) as f64,
            (dims[1] - 1) as f64,
            (dims[2] - 1) as f64,
        ];
        let window =
            crate::segment_lists::ray_box(o, crate::segment_lists::inverse(d), [0.0; 3], hi)
                .and_then(|(t0, t1)| {
                    let k0 = (t0.max(0.0) / self.step).ceil();
                    let k1 = (t1 / self.step).floor();
                    (k1 >= k0 && k1 >= 0.0)
                        .then(|| (k0 as u32, k1.min(u32::MAX as f64 - 1.0) as u32))
                });
        let (k_first, k_last) = window.unwrap_or((1, 0));
        PixelRay {
            origin: [o[0] as f32, o[1] as f32, o[2] as f32],
            dir: [d[0] as f32, d[1] as f32, d[2] as f32],
            k_first,
            k_last,
            dir_world: [d_w[0] as f32, d_w[1] as f32, d_w[2] as f32],
        }
    }
}

/// Renders a tile with the given kernel; `out` is `TILE * TILE` premultiplied RGBA, row-major over
/// the tile's own width.
pub fn render_tile(
    kind: KernelKind,
    ctx: &KernelCtx<'_>,
    work: &TileWork,
    out: &mut [[f32; 4]],
) -> TileCounters {
    // The SIMD kernels check the CPU themselves (a cached flag) and hand tiles they cannot take
    // (CPUs without the feature, dense volumes of 2^32 - 4 samples or more, shading
    // coefficients their `pow` does not cover) to the scalar kernel.
    match kind {
        #[cfg(target_arch = "x86_64")]
        KernelKind::Avx2 => avx2::render_tile_avx2(ctx, work, out),
        #[cfg(target_arch = "x86_64")]
        KernelKind::Avx512 => avx512::render_tile_avx512(ctx, work, out),
        _ => scalar::render_tile(ctx, work, out),
    }
}

//! A rendered tile's premultiplied RGBA to the frame's pixels: composited over the background,
//! un-premultiplied (straight alpha) and, for 8-bit output, rounded to bytes.
//!
//! The workers run this per tile while it is in cache. The per-pixel scalar code (one division
//! per channel, clamps and conversions per channel) cost a fifth of the kernel's time on a
//! sparse frame (fuel 256³, 512²); on x86_64 one pixel is one SSE2 vector instead (SSE2 is part
//! of the x86_64 baseline, so no run-time dispatch). Both paths compute the same `f32`
//! operations in the same order, so they agree bit for bit (tested).

/// The background a frame composites over.
#[derive(Debug, Clone, Copy)]
pub struct Background {
    /// Straight (r, g, b, a) in 0..1.
    pub rgba: [f32; 4],
}

impl Background {
    pub fn new(rgba: [f32; 4]) -> Self {
        Self { rgba }
    }

    /// The straight-alpha colour of premultiplied `p` over the background (the reference the
    /// vector path follows).
    #[inline]
    pub fn over(&self, p: [f32; 4]) -> [f32; 4] {
        let bg = self.rgba;
        let w = 1.0 - p[3];
        let a = p[3] + w * bg[3];
        let c = [
            p[0] + w * bg[3] * bg[0],
            p[1] + w * bg[3] * bg[1],
            p[2] + w * bg[3] * bg[2],
        ];
        if a > 0.0 {
            [c[0] / a, c[1] / a, c[2] / a, a]
        } else {
            [0.0; 4]
        }
    }

    /// [`Self::over`] for every pixel of `tile` in place; with `bytes`, also their rounded
    /// bytes ([`to_bytes`]) into it (`bytes.len() >= tile.len()`).
    pub fn finish_tile(&self, tile: &mut [[f32; 4]], bytes: Option<&mut [[u8; 4]]>) {
        #[cfg(target_arch = "x86_64")]
        {
            sse2::finish_tile(self, tile, bytes);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            for p in tile.iter_mut() {
                *p = self.over(*p);
            }
            if let Some(bytes) = bytes {
                for (b, p) in bytes.iter_mut().zip(tile.iter()) {
                    *b = to_bytes(p);
                }
            }
        }
    }
}

/// One straight-alpha float pixel as rounded bytes (NaN becomes 0).
#[inline]
pub fn to_bytes(p: &[f32; 4]) -> [u8; 4] {
    p.map(|c| (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
}

#[cfg(target_arch = "x86_64")]
mod sse2 {
    use core::arch::x86_64::*;

    use super::Background;

    /// SSE2 is in every x86_64 CPU, so the intrinsics below are always available.
    pub(super) fn finish_tile(
        bg: &Background,
        tile: &mut [[f32; 4]],
        bytes: Option<&mut [[u8; 4]]>,
    ) {
        let [r, g, b, a] = bg.rgba;
        // SAFETY: SSE2 is part of the x86_64 baseline; loads and stores are of 16-byte pixels
        // inside `tile` (unaligned forms) and of 4-byte pixels inside `bytes`.
        unsafe {
            let bg_rgb1 = _mm_setr_ps(r, g, b, 1.0);
            let bg_a = _mm_set1_ps(a);
            let one = _mm_set1_ps(1.0);
            let zero = _mm_setzero_ps();
            let alpha_lane = _mm_castsi128_ps(_mm_setr_epi32(0, 0, 0, -1));
            let scale = _mm_set1_ps(255.0);
            let half = _mm_set1_ps(0.5);
            let mut bytes = bytes;
            for (i, px) in tile.iter_mut().enumerate() {
                let p = _mm_loadu_ps(px.as_ptr());
                // w = 1 - alpha; c = p + (w · bg_a) · (r, g, b, 1): channel 3 is
                // p3 + w · bg_a, the scalar code's `a`, in the same operation order.
                let w = _mm_sub_ps(one, _mm_shuffle_ps::<0xFF>(p, p));
                let c = _mm_add_ps(p, _mm_mul_ps(_mm_mul_ps(w, bg_a), bg_rgb1));
                let av = _mm_shuffle_ps::<0xFF>(c, c);
                let q = _mm_div_ps(c, av);
                // (c / a) for r, g, b and a itself in the alpha lane; 0 where a ≤ 0 (or NaN).
                let straight = _mm_or_ps(_mm_andnot_ps(alpha_lane, q), _mm_and_ps(alpha_lane, c));
                let out = _mm_and_ps(straight, _mm_cmpgt_ps(av, zero));
                _mm_storeu_ps(px.as_mut_ptr(), out);
                if let Some(bytes) = bytes.as_deref_mut() {
                    // max first: a NaN channel becomes 0, like `clamp` + `as u8`.
                    let cl = _mm_min_ps(_mm_max_ps(out, zero), one);
                    let v = _mm_cvttps_epi32(_mm_add_ps(_mm_mul_ps(cl, scale), half));
                    let v16 = _mm_packs_epi32(v, v);
                    let v8 = _mm_packus_epi16(v16, v16);
                    bytes[i] = (_mm_cvtsi128_si32(v8) as u32).to_le_bytes();
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator (no dependency needed for a test).
    fn lcg(state: &mut u64) -> f32 {
        *state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((*state >> 40) as f32) / (1u64 << 24) as f32
    }

    #[test]
    fn vector_path_matches_scalar_bit_for_bit() {
        let mut s = 7u64;
        let backgrounds = [
            [0.0; 4],
            [1.0, 1.0, 1.0, 1.0],
            [0.2, 0.4, 0.9, 0.5],
            [0.3, 0.0, 0.7, 0.0],
        ];
        for bg in backgrounds {
            let bg = Background::new(bg);
            let mut tile: Vec<[f32; 4]> = (0..4096)
                .map(|i| {
                    let a = match i % 5 {
                        0 => 0.0,
                        1 => 1.0,
                        _ => lcg(&mut s),
                    };
                    // Premultiplied: colour ≤ alpha, with a few out-of-range values.
                    let c = [lcg(&mut s) * a, lcg(&mut s) * a, lcg(&mut s) * a * 1.2];
                    [c[0], c[1], c[2], a]
                })
                .collect();
            tile.push([0.5, f32::NAN, 0.1, 0.6]);
            tile.push([0.0, 0.0, 0.0, -0.0]);
            let want: Vec<[f32; 4]> = tile.iter().map(|&p| bg.over(p)).collect();
            let want_bytes: Vec<[u8; 4]> = want.iter().map(to_bytes).collect();
            let mut bytes = vec![[0u8; 4]; tile.len()];
            bg.finish_tile(&mut tile, Some(&mut bytes));
            for (i, (g, w)) in tile.iter().zip(&want).enumerate() {
                let same = g
                    .iter()
                    .zip(w)
                    .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
                assert!(same, "pixel {i}: {g:?} vs {w:?} (background {:?})", bg.rgba);
            }
            assert_eq!(bytes, want_bytes, "background {:?}", bg.rgba);
        }
    }
}

//! 1-D transfer functions and their per-frame lookup tables.
//!
//! A [`TransferFunction`] maps a data value (in data units) to colour (0..1) and opacity, both
//! piecewise-linear between control points and clamped outside them. Opacity is per unit world
//! length (like VTK's `ScalarOpacityUnitDistance`): a sample taken every `step` world units uses
//! the corrected opacity `1 - (1 - a)^(step / unit_distance)`.
//!
//! A [`Table`] tabulates the corrected, opacity-premultiplied colour over the kernel's sample
//! domain (raw `u8` values or `u16` codes, see [`crate::volume`]) — over the codes the volume
//! holds, not all 65,536, so that 16-bit data of a narrow range (labels 0..300, a CT's
//! integers) gets its 4,096 entries there instead of one per 16 values — and answers "can any value in
//! [lo, hi] be visible?" in O(1) with a sparse max table, which is what empty-space classification
//! of the min/max tree asks; a new transfer function therefore needs no tree rebuild.

use serde::{Deserialize, Serialize};

use crate::RenderError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransferFunction {
    /// (value, opacity per unit length in [0, 1]), values strictly increasing.
    pub opacity: Vec<(f64, f64)>,
    /// (value, [r, g, b] in [0, 1]), values strictly increasing.
    pub color: Vec<(f64, [f64; 3])>,
    /// World length the opacities refer to.
    #[serde(default = "one")]
    pub unit_distance: f64,
}

fn one() -> f64 {
    1.0
}

fn check_points<T>(points: &[(f64, T)], what: &str) -> Result<(), RenderError> {
    if points.is_empty() {
        return Err(RenderError::InvalidArgument(format!(
            "transfer function has no {what} points"
        )));
    }
    for (i, (v, _)) in points.iter().enumerate() {
        if !v.is_finite() {
            return Err(RenderError::InvalidArgument(format!(
                "{what} point {i} has a non-finite value"
            )));
        }
        if i > 0 && *v <= points[i - 1].0 {
            return Err(RenderError::InvalidArgument(format!(
                "{what} point values must increase strictly: point {i} ({v}) follows {}",
                points[i - 1].0
            )));
        }
    }
    Ok(())
}

fn lerp_points<const N: usize>(points: &[(f64, [f64; N])], v: f64) -> [f64; N] {
    let first = points[0];
    if v <= first.0 {
        return first.1;
    }
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        if v <= b.0 {
            let f = (v - a.0) / (b.0 - a.0);
            let mut out = [0.0; N];
            for (c, o) in out.iter_mut().enumerate() {
                *o = a.1[c] + f * (b.1[c] - a.1[c]);
            }
            return out;
        }
    }
    points[points.len() - 1].1
}

impl TransferFunction {
    pub fn validate(&self) -> Result<(), RenderError> {
        check_points(&self.opacity, "opacity")?;
        check_points(&self.color, "color")?;
        for (i, (_, a)) in self.opacity.iter().enumerate() {
            if !(0.0..=1.0).contains(a) {
                return Err(RenderError::InvalidArgument(format!(
                    "opacity point {i} is {a}, outside [0, 1]"
                )));
            }
        }
        for (i, (_, c)) in self.color.iter().enumerate() {
            if c.iter().any(|x| !(0.0..=1.0).contains(x)) {
                return Err(RenderError::InvalidArgument(format!(
                    "color point {i} is {c:?}, outside [0, 1]"
                )));
            }
        }
        if !(self.unit_distance > 0.0 && self.unit_distance.is_finite()) {
            return Err(RenderError::InvalidArgument(format!(
                "opacity unit distance must be > 0, got {}",
                self.unit_distance
            )));
        }
        Ok(())
    }

    pub fn opacity_at(&self, v: f64) -> f64 {
        let pts: Vec<(f64, [f64; 1])> = self.opacity.iter().map(|&(x, a)| (x, [a])).collect();
        lerp_points(&pts, v)[0]
    }

    pub fn color_at(&self, v: f64) -> [f64; 3] {
        lerp_points(&self.color, v)
    }

    /// True when no value has opacity > 0: every frame would be empty.
    pub fn is_transparent(&self) -> bool {
        self.opacity.iter().all(|&(_, a)| a <= 0.0)
    }
}

/// Number of table entries: fine enough that a nearest-entry lookup is invisible next to the
/// trilinear reconstruction error, small enough (64 KiB) to stay in L1/L2 for the gathers.
pub const TABLE_LEN: usize = 4096;

/// The per-frame lookup table in the kernel's sample domain.
#[derive(Debug, Clone)]
pub struct Table {
    /// Premultiplied, opacity-corrected (r·a, g·a, b·a, a) per entry.
    pub rgba: Vec<[f32; 4]>,
    /// Unpremultiplied colour per entry (shading needs it); the 4th float is 0, so the SIMD
    /// kernels read entries as 16-byte rows like `rgba`.
    pub color: Vec<[f32; 4]>,
    /// entry = ⌊sample · index_scale + index_bias⌋, i.e. the nearest entry to
    /// `(sample − lo) / (hi − lo) · (TABLE_LEN − 1)` over the table's sample domain [lo, hi]
    /// (samples are raw u8 values or u16 codes); `index_bias` = 0.5 − lo · index_scale.
    pub index_scale: f32,
    pub index_bias: f32,
    /// The first entry with a non-zero opacity (`TABLE_LEN` when there is none): samples below
    /// it are invisible, so a SIMD step whose sampling lanes all fall below it skips the table
    /// rows and the compositing (aneurism kernel-only frames about 10 % faster). Found once
    /// here: scanning for it per tile was 1.5 % of an engine frame.
    pub first_visible: usize,
    /// sparse[l][i] = max corrected opacity over entries [i, i + 2^l).
    sparse: Vec<Vec<f32>>,
}

impl Table {
    /// The table over samples `0..=sample_max`; see [`Table::build_over`].
    pub fn build(
        tf: &TransferFunction,
        sample_max: f64,
        value_of_sample: impl Fn(f64) -> f64,
        step_world: f64,
    ) -> Result<Self, RenderError> {
        Self::build_over(tf, (0.0, sample_max), value_of_sample, step_world)
    }

    /// The table over the sample domain `[lo, hi]` (every sample a frame can take lies there:
    /// the volume's smallest and largest sample); `value_of_sample(s)` maps a sample-domain
    /// value to data units.
    pub fn build_over(
        tf: &TransferFunction,
        (lo, hi): (f64, f64),
        value_of_sample: impl Fn(f64) -> f64,
        step_world: f64,
    ) -> Result<Self, RenderError> {
        if !(lo.is_finite() && hi > lo && hi.is_finite()) {
            return Err(RenderError::InvalidArgument(format!(
                "bad sample domain ({lo}, {hi}) for the transfer-function table"
            )));
        }
        tf.validate()?;
        if !(step_world > 0.0 && step_world.is_finite()) {
            return Err(RenderError::InvalidArgument(format!(
                "sample distance must be > 0, got {step_world}"
            )));
        }
        let n = TABLE_LEN;
        let scale = (n - 1) as f64 / (hi - lo);
        let index_scale = scale as f32;
        let index_bias = (0.5 - lo * f64::from(index_scale)) as f32;
        let exponent = step_world / tf.unit_distance;
        let mut rgba = Vec::with_capacity(n);
        let mut color = Vec::with_capacity(n);
        for i in 0..n {
            let s = lo + i as f64 / (n - 1) as f64 * (hi - lo);
            let v = value_of_sample(s);
            let a = tf.opacity_at(v).clamp(0.0, 1.0);
            let a = if a >= 1.0 {
                1.0
            } else {
                1.0 - (1.0 - a).powf(exponent)
            };
            let c = tf.color_at(v);
            rgba.push([
                (c[0] * a) as f32,
                (c[1] * a) as f32,
                (c[2] * a) as f32,
                a as f32,
            ]);
            color.push([c[0] as f32, c[1] as f32, c[2] as f32, 0.0]);
        }
        let mut sparse = vec![rgba.iter().map(|e| e[3]).collect::<Vec<f32>>()];
        let mut len = 1;
        while 2 * len <= n {
            let prev = &sparse[sparse.len() - 1];
            let next: Vec<f32> = (0..=n - 2 * len)
                .map(|i| prev[i].max(prev[i + len]))
                .collect();
            sparse.push(next);
            len *= 2;
        }
        let first_visible = rgba.iter().position(|e| e[3] > 0.0).unwrap_or(n);
        Ok(Self {
            rgba,
            color,
            index_scale,
            index_bias,
            first_visible,
            sparse,
        })
    }

    /// The entry a sample value maps to (what the kernels compute).
    #[inline]
    pub fn entry(&self, sample: f32) -> usize {
        let e = (sample * self.index_scale + self.index_bias) as usize;
        e.min(TABLE_LEN - 1)
    }

    /// Max corrected opacity over all samples in [lo, hi] (sample domain): a trilinear sample of
    /// values in [lo, hi] lies in [lo, hi] and maps to an entry between theirs.
    pub fn max_alpha(&self, lo: f32, hi: f32) -> f32 {
        let (a, b) = (self.entry(lo), self.entry(hi));
        let len = b - a + 1;
        let l = (usize::BITS - 1 - len.leading_zeros()) as usize;
        self.sparse[l][a].max(self.sparse[l][b + 1 - (1 << l)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp() -> TransferFunction {
        TransferFunction {
            opacity: vec![(100.0, 0.0), (255.0, 0.2)],
            color: vec![(0.0, [1.0, 0.0, 0.0]), (255.0, [0.0, 0.0, 1.0])],
            unit_distance: 1.0,
        }
    }

    #[test]
    fn piecewise_linear_and_clamped() {
        let tf = ramp();
        assert_eq!(tf.opacity_at(50.0), 0.0);
        assert!((tf.opacity_at(177.5) - 0.1).abs() < 1e-12);
        assert_eq!(tf.opacity_at(1000.0), 0.2);
        let c = tf.color_at(127.5);
        assert!((c[0] - 0.5).abs() < 1e-12 && (c[2] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn opacity_correction_composes() {
        // Two half steps must absorb as much as one full step.
        let tf = ramp();
        let full = Table::build(&tf, 255.0, |s| s, 1.0).unwrap();
        let half = Table::build(&tf, 255.0, |s| s, 0.5).unwrap();
        let e = full.entry(255.0);
        let a1 = full.rgba[e][3];
        let ah = half.rgba[e][3];
        assert!((1.0 - (1.0 - ah) * (1.0 - ah) - a1).abs() < 1e-6);
    }

    #[test]
    fn range_max_matches_brute_force() {
        let tf = TransferFunction {
            opacity: vec![
                (0.0, 0.0),
                (60.0, 0.0),
                (61.0, 0.7),
                (62.0, 0.0),
                (200.0, 0.0),
                (255.0, 0.3),
            ],
            color: vec![(0.0, [1.0; 3])],
            unit_distance: 1.0,
        };
        let t = Table::build(&tf, 255.0, |s| s, 1.0).unwrap();
        for &(lo, hi) in &[
            (0.0, 59.0),
            (0.0, 61.0),
            (61.0, 61.0),
            (62.5, 199.0),
            (10.0, 255.0),
            (255.0, 255.0),
        ] {
            let brute = (t.entry(lo)..=t.entry(hi))
                .map(|e| t.rgba[e][3])
                .fold(0.0f32, f32::max);
            assert_eq!(t.max_alpha(lo, hi), brute, "[{lo}, {hi}]");
        }
        assert_eq!(t.max_alpha(0.0, 59.0), 0.0);
        assert!(t.max_alpha(60.5, 61.5) > 0.0);
    }

    #[test]
    fn bad_functions_are_rejected() {
        let mut tf = ramp();
        tf.opacity.clear();
        assert!(tf
            .validate()
            .unwrap_err()
            .to_string()
            .contains("no opacity"));
        let mut tf = ramp();
        tf.opacity = vec![(1.0, 0.1), (1.0, 0.2)];
        assert!(tf.validate().unwrap_err().to_string().contains("increase"));
        let mut tf = ramp();
        tf.color[0].1 = [2.0, 0.0, 0.0];
        assert!(tf.validate().is_err());
        let mut tf = ramp();
        tf.opacity[0].1 = f64::NAN;
        assert!(tf.validate().is_err());
    }
}

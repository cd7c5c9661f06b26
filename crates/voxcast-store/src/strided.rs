//! n-D strided copies between a chunk and a box of the field, driven by per-axis byte-offset lists.
//! One routine serves the writer (field tile → chunk) and the reader (chunk → query output).

/// Byte offsets, along one axis, of the elements to copy: `src[i]` in the source, `dst[i]` in the
/// destination. Both lists have the same length and are strictly increasing.
#[derive(Debug, Clone, Default)]
pub struct AxisOffsets {
    pub src: Vec<usize>,
    pub dst: Vec<usize>,
}

impl AxisOffsets {
    pub fn len(&self) -> usize {
        self.src.len()
    }

    pub fn is_empty(&self) -> bool {
        self.src.is_empty()
    }

    /// Offsets are strictly increasing (every caller builds them from ascending indices), so
    /// they are contiguous exactly when they span `len` elements.
    fn contiguous(offsets: &[usize], item: usize) -> bool {
        match (offsets.first(), offsets.last()) {
            (Some(&a), Some(&b)) => b - a == (offsets.len() - 1) * item,
            _ => false,
        }
    }
}

/// Largest byte touched (exclusive) in source and destination, to check bounds once.
fn extents(axes: &[&AxisOffsets], item: usize) -> (usize, usize) {
    let mut s = item;
    let mut d = item;
    for a in axes {
        s += a.src.iter().copied().max().unwrap_or(0);
        d += a.dst.iter().copied().max().unwrap_or(0);
    }
    (s, d)
}

/// Copies every element of the outer product of `axes` from `src` to `dst`.
///
/// # Safety
/// `src` must be valid for reads and `dst` for writes over the extents the offsets reach
/// (checked by the safe callers), and no other thread may write the destination elements named.
unsafe fn copy_raw(src: *const u8, dst: *mut u8, axes: &[&AxisOffsets], item: usize) {
    let Some((last, outer)) = axes.split_last() else {
        // SAFETY: the caller guarantees one element is in bounds at both pointers.
        unsafe { std::ptr::copy_nonoverlapping(src, dst, item) };
        return;
    };
    if outer.is_empty() {
        let rows =
            AxisOffsets::contiguous(&last.src, item) && AxisOffsets::contiguous(&last.dst, item);
        if rows && !last.is_empty() {
            // SAFETY: contiguous runs inside the extents the caller checked.
            unsafe {
                std::ptr::copy_nonoverlapping(
                    src.add(last.src[0]),
                    dst.add(last.dst[0]),
                    last.len() * item,
                )
            };
            return;
        }
        match item {
            1 => inner::<1>(src, dst, last),
            2 => inner::<2>(src, dst, last),
            4 => inner::<4>(src, dst, last),
            8 => inner::<8>(src, dst, last),
            _ => {
                for (&s, &d) in last.src.iter().zip(&last.dst) {
                    // SAFETY: offsets are inside the checked extents.
                    unsafe { std::ptr::copy_nonoverlapping(src.add(s), dst.add(d), item) };
                }
            }
        }
        return;
    }
    let (first, rest) = axes.split_first().unwrap_or((last, &[]));
    for (&s, &d) in first.src.iter().zip(&first.dst) {
        // SAFETY: as above; the offsets compose within the checked extents.
        unsafe { copy_raw(src.add(s), dst.add(d), rest, item) };
    }

    fn inner<const N: usize>(src: *const u8, dst: *mut u8, axis: &AxisOffsets) {
        for (&s, &d) in axis.src.iter().zip(&axis.dst) {
            // SAFETY: offsets are inside the extents checked by the safe callers.
            unsafe {
                std::ptr::write_unaligned(
                    dst.add(d) as *mut [u8; N],
                    std::ptr::read_unaligned(src.add(s) as *const [u8; N]),
                )
            };
        }
    }
}

/// Most axes a copy handles.
const MAX_AXES: usize = 8;

/// Folds single-element axes into base offsets so the innermost remaining axis is a real one
/// (a slice's own axis has one element; iterating it innermost would copy element by element).
fn fold<'a>(axes: &[&'a AxisOffsets]) -> (usize, usize, [&'a AxisOffsets; MAX_AXES], usize) {
    static NONE: AxisOffsets = AxisOffsets {
        src: Vec::new(),
        dst: Vec::new(),
    };
    let mut kept: [&AxisOffsets; MAX_AXES] = [&NONE; MAX_AXES];
    let (mut s, mut d, mut k) = (0usize, 0usize, 0usize);
    for a in axes {
        if a.len() == 1 {
            s += a.src[0];
            d += a.dst[0];
        } else {
            kept[k] = a;
            k += 1;
        }
    }
    (s, d, kept, k)
}

/// Checks `axes` against both buffers and folds single-element axes into base offsets.
/// `None`: an offset leaves a buffer (or too many axes); `Some(None)`: nothing to copy.
#[allow(clippy::type_complexity)]
fn prepare<'a>(
    axes: &[&'a AxisOffsets],
    item: usize,
    src_len: usize,
    dst_len: usize,
) -> Option<Option<(usize, usize, [&'a AxisOffsets; MAX_AXES], usize)>> {
    if axes.iter().any(|a| a.is_empty()) {
        return Some(None);
    }
    if axes.len() > MAX_AXES {
        return None;
    }
    let (s, d) = extents(axes, item);
    if s > src_len || d > dst_len {
        return None;
    }
    Some(Some(fold(axes)))
}

/// Safe copy between slices. Returns `false` (copying nothing) if the offsets leave either slice.
pub fn copy_nd(src: &[u8], dst: &mut [u8], axes: &[&AxisOffsets], item: usize) -> bool {
    match prepare(axes, item, src.len(), dst.len()) {
        None => false,
        Some(None) => true,
        Some(Some((bs, bd, kept, k))) => {
            // SAFETY: bounds checked by `prepare` (folding only moves offsets into the base);
            // `dst` is exclusively borrowed.
            unsafe {
                copy_raw(
                    src.as_ptr().add(bs),
                    dst.as_mut_ptr().add(bd),
                    &kept[..k],
                    item,
                )
            };
            true
        }
    }
}

/// A destination shared by threads that write disjoint elements (the reader's output: every
/// output element belongs to exactly one chunk of exactly one array).
#[derive(Debug, Clone, Copy)]
pub struct SharedOut {
    ptr: *mut u8,
    len: usize,
}

// SAFETY: writers touch disjoint elements (see `copy_into_shared`), and the buffer outlives them.
unsafe impl Send for SharedOut {}
// SAFETY: as above.
unsafe impl Sync for SharedOut {}

impl SharedOut {
    pub fn new(buf: &mut [u8]) -> Self {
        SharedOut {
            ptr: buf.as_mut_ptr(),
            len: buf.len(),
        }
    }
}

/// Copies into a shared destination. Returns `false` if the offsets leave either buffer.
///
/// # Safety
/// The caller guarantees that no other thread writes the destination elements named by `axes`
/// concurrently and that the buffer behind `dst` is alive.
pub unsafe fn copy_into_shared(
    src: &[u8],
    dst: SharedOut,
    axes: &[&AxisOffsets],
    item: usize,
) -> bool {
    match prepare(axes, item, src.len(), dst.len) {
        None => false,
        Some(None) => true,
        Some(Some((bs, bd, kept, k))) => {
            // SAFETY: bounds checked by `prepare`; disjointness is the caller's contract.
            unsafe { copy_raw(src.as_ptr().add(bs), dst.ptr.add(bd), &kept[..k], item) };
            true
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn singleton_axes_fold_into_the_base() {
        // src 3x1x4 u8 copied whole into a dst with a singleton middle axis at offset 100.
        let src: Vec<u8> = (0..12).collect();
        let mut dst = vec![0u8; 200];
        let a0 = AxisOffsets {
            src: vec![0, 4, 8],
            dst: vec![0, 10, 20],
        };
        let a1 = AxisOffsets {
            src: vec![0],
            dst: vec![100],
        };
        let a2 = AxisOffsets {
            src: vec![0, 1, 2, 3],
            dst: vec![0, 1, 2, 3],
        };
        assert!(copy_nd(&src, &mut dst, &[&a0, &a1, &a2], 1));
        assert_eq!(&dst[100..104], &[0, 1, 2, 3]);
        assert_eq!(&dst[120..124], &[8, 9, 10, 11]);
        // an all-singleton copy moves one element
        let mut one = vec![0u8; 200];
        assert!(copy_nd(
            &src,
            &mut one,
            &[&AxisOffsets {
                src: vec![5],
                dst: vec![7]
            }],
            1
        ));
        assert_eq!(one[7], 5);
    }

    #[test]
    fn copies_a_strided_box() {
        // src 4x6 u16, take rows 1,3 and columns 0,2,4 into a dense 2x3.
        let src: Vec<u8> = (0u16..24).flat_map(|v| v.to_ne_bytes()).collect();
        let mut dst = vec![0u8; 12];
        let axes = [
            AxisOffsets {
                src: vec![12, 36],
                dst: vec![0, 6],
            },
            AxisOffsets {
                src: vec![0, 4, 8],
                dst: vec![0, 2, 4],
            },
        ];
        let refs: Vec<&AxisOffsets> = axes.iter().collect();
        assert!(copy_nd(&src, &mut dst, &refs, 2));
        let got: Vec<u16> = dst
            .chunks(2)
            .map(|c| u16::from_ne_bytes([c[0], c[1]]))
            .collect();
        assert_eq!(got, vec![6, 8, 10, 18, 20, 22]);
        let bad = [AxisOffsets {
            src: vec![100],
            dst: vec![0],
        }];
        assert!(!copy_nd(&src, &mut dst, &[&bad[0]], 2));
    }
}

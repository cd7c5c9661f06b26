//! The marching-cubes case table, derived rather than typed in.
//!
//! Corner `c` of a cube is `(x, y, z) = (c & 1, c >> 1 & 1, c >> 2 & 1)`; a corner is *above* when
//! its value is greater than the level. Edge `e = 4·axis + combo` joins the two corners that
//! differ along `axis`, `combo` enumerating the other two coordinates (lower axis first).
//!
//! On each face the contour separates above from below corners; where a face is ambiguous (above
//! corners on one diagonal), the rule is always to cut off the above corners one by one. The rule
//! depends only on the face's four corners, so two cubes sharing a face build the same segments
//! there and the surface has no cracks. Segments are directed (entering the above run → leaving
//! it, walking each face counter-clockwise seen from outside the cube), so they chain into closed
//! loops with consistent orientation; each loop is triangulated as a fan.

use std::sync::OnceLock;

/// Corners of edge `e`.
pub fn edge_corners(e: usize) -> (usize, usize) {
    let axis = e / 4;
    let combo = e % 4;
    let others: [usize; 2] = match axis {
        0 => [1, 2],
        1 => [0, 2],
        _ => [0, 1],
    };
    let base = ((combo & 1) << others[0]) | (((combo >> 1) & 1) << others[1]);
    (base, base | (1 << axis))
}

/// The edge joining corners `a` and `b` (which differ in exactly one coordinate).
fn edge_between(a: usize, b: usize) -> usize {
    let diff = a ^ b;
    let axis = diff.trailing_zeros() as usize;
    let lo = a & b;
    let others: [usize; 2] = match axis {
        0 => [1, 2],
        1 => [0, 2],
        _ => [0, 1],
    };
    let combo = ((lo >> others[0]) & 1) | (((lo >> others[1]) & 1) << 1);
    4 * axis + combo
}

/// The six faces, each as its four corners counter-clockwise seen from outside the cube.
fn faces() -> [[usize; 4]; 6] {
    let mut out = [[0usize; 4]; 6];
    let mut i = 0;
    for axis in 0..3 {
        for side in 0..2 {
            // (u, v) with u × v along +axis; swapped for the face whose outward normal is −axis.
            let (mut u, mut v) = match axis {
                0 => (1, 2),
                1 => (2, 0),
                _ => (0, 1),
            };
            if side == 0 {
                std::mem::swap(&mut u, &mut v);
            }
            let corner = |cu: usize, cv: usize| (side << axis) | (cu << u) | (cv << v);
            out[i] = [corner(0, 0), corner(1, 0), corner(1, 1), corner(0, 1)];
            i += 1;
        }
    }
    out
}

/// One closed contour of a cube: its crossing edges in order. `center` loops are triangulated
/// around a vertex at the loop's centroid (private to the cube); the others as a fan from their
/// first edge. A fan chord joining two edges on one cube face could coincide with a chord of the
/// neighbouring cube, giving an edge of four triangles; such loops use the centre.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Loop {
    pub edges: Vec<u8>,
    pub center: bool,
}

impl Loop {
    /// Triangles as indices into `edges`, with `edges.len()` standing for the centre vertex
    /// (an iterator: the extractor calls this for every cube it triangulates).
    pub fn triangles(&self) -> impl Iterator<Item = [usize; 3]> + '_ {
        let n = self.edges.len();
        let (center, fan) = if self.center {
            (0..n, 0..0)
        } else {
            (0..0, 1..n.saturating_sub(1))
        };
        center
            .map(move |i| [i, (i + 1) % n, n])
            .chain(fan.map(|i| [0, i, i + 1]))
    }
}

/// The two faces (indices into [`faces`]) an edge lies on.
fn faces_of_edge(e: usize) -> [usize; 2] {
    let (a, b) = edge_corners(e);
    let mut out = [usize::MAX; 2];
    let mut k = 0;
    for (i, f) in faces().iter().enumerate() {
        if f.contains(&a) && f.contains(&b) && k < 2 {
            out[k] = i;
            k += 1;
        }
    }
    out
}

fn share_face(e1: usize, e2: usize) -> bool {
    let (f1, f2) = (faces_of_edge(e1), faces_of_edge(e2));
    f1.iter().any(|f| f2.contains(f))
}

/// Loops of cube configuration `case` (bit c set = corner c above).
fn triangulate(case: usize) -> Vec<Loop> {
    let above = |c: usize| (case >> c) & 1 == 1;
    // Directed segments: start edge → end edge.
    let mut next = [usize::MAX; 12];
    for face in faces() {
        let edges: Vec<usize> = (0..4)
            .map(|i| edge_between(face[i], face[(i + 1) % 4]))
            .collect();
        let signs: Vec<bool> = face.iter().map(|&c| above(c)).collect();
        let crossings = (0..4).filter(|&i| signs[i] != signs[(i + 1) % 4]).count();
        if crossings == 0 {
            continue;
        }
        if crossings == 4 {
            // Ambiguous: cut off each above corner i: edge (i−1, i) → edge (i, i+1).
            for i in 0..4 {
                if signs[i] {
                    next[edges[(i + 3) % 4]] = edges[i];
                }
            }
            continue;
        }
        // Two crossings: enter the above run at edge (i−1, i), leave it at edge (j, j+1).
        let enter = (0..4).find(|&i| !signs[i] && signs[(i + 1) % 4]);
        let leave = (0..4).find(|&i| signs[i] && !signs[(i + 1) % 4]);
        if let (Some(a), Some(b)) = (enter, leave) {
            next[edges[a]] = edges[b];
        }
    }
    let mut used = [false; 12];
    let mut loops = Vec::new();
    for start in 0..12 {
        if next[start] == usize::MAX || used[start] {
            continue;
        }
        let mut lp = Vec::new();
        let mut e = start;
        while !used[e] && next[e] != usize::MAX {
            used[e] = true;
            lp.push(e);
            e = next[e];
        }
        let n = lp.len();
        // A fan start whose chords never join two edges of one face.
        let fan =
            (0..n).find(|&s| (2..n.saturating_sub(1)).all(|i| !share_face(lp[s], lp[(s + i) % n])));
        let edges: Vec<u8> = match fan {
            Some(s) => (0..n).map(|i| lp[(s + i) % n] as u8).collect(),
            None => lp.iter().map(|&e| e as u8).collect(),
        };
        loops.push(Loop {
            edges,
            center: fan.is_none(),
        });
    }
    loops
}

/// The table: the loops of each case.
pub fn table() -> &'static [Vec<Loop>; 256] {
    static TABLE: OnceLock<[Vec<Loop>; 256]> = OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(triangulate))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edges_roundtrip() {
        for e in 0..12 {
            let (a, b) = edge_corners(e);
            assert_eq!((a ^ b).count_ones(), 1);
            assert_eq!(edge_between(a, b), e);
        }
    }

    #[test]
    fn trivial_cases_are_empty_and_single_corners_are_one_triangle() {
        let t = table();
        assert!(t[0].is_empty() && t[255].is_empty());
        for c in 0..8 {
            for case in [1 << c, 255 ^ (1 << c)] {
                assert_eq!(t[case].len(), 1, "case {case}");
                assert_eq!(t[case][0].triangles().count(), 1, "case {case}");
            }
        }
    }

    #[test]
    fn every_case_is_a_closed_surface_inside_the_cube() {
        // Each crossing edge is used by an even number of triangle sides, every used edge is a
        // crossing edge, and every crossing edge is used.
        for (case, loops) in table().iter().enumerate() {
            let crossing: Vec<bool> = (0..12)
                .map(|e| {
                    let (a, b) = edge_corners(e);
                    ((case >> a) & 1) != ((case >> b) & 1)
                })
                .collect();
            let mut used = [false; 12];
            for l in loops {
                for &e in &l.edges {
                    assert!(crossing[e as usize], "case {case}: edge {e} does not cross");
                    assert!(!used[e as usize], "case {case}: edge {e} in two loops");
                    used[e as usize] = true;
                }
            }
            for e in 0..12 {
                assert_eq!(used[e], crossing[e], "case {case}: edge {e}");
            }
        }
    }
}

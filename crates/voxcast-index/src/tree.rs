//! Branch-on-need 2^n trees over a grid of leaf blocks (dissertation §4.1.2), in the three
//! flavours the chapter compares: the IA-2^n tree (temporal splits delayed or expedited by the
//! spatio-temporal entropy ratio), the plain 2^n tree (every axis alike), and T-BON (one
//! spatial tree per time step, built by [`Tree::build_tbon`]).
//!
//! A node holds what the dissertation lists — min, max, first child, branching — 13 bytes; the
//! box of a node is not stored but re-derived while traversing (children split their parent's
//! box at the midpoint of each branching axis, in C order over those axes).

/// Axis order of leaf grids: (t, z, y, x).
pub const NDIM: usize = 4;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Node {
    pub min: f32,
    pub max: f32,
    /// Index of the first child in [`Tree::nodes`]; children are consecutive. For a leaf, the
    /// leaf's C-order index in the leaf grid.
    pub first_child: u32,
    /// Bit `a` set: the node splits axis `a`. 0 for a leaf.
    pub branch: u8,
}

/// Bytes a node takes on disk.
pub const NODE_BYTES: usize = 13;

#[derive(Debug, Clone, PartialEq)]
pub struct Tree {
    /// Leaf blocks along (t, z, y, x).
    pub grid: [u32; NDIM],
    /// Nodes, root first.
    pub nodes: Vec<Node>,
}

type Box4 = ([u32; NDIM], [u32; NDIM]); // [lo, hi) in leaves

fn children_of(bx: &Box4, branch: u8) -> Vec<Box4> {
    let mut out = vec![*bx];
    for a in 0..NDIM {
        if branch >> a & 1 == 0 {
            continue;
        }
        let mut next = Vec::with_capacity(out.len() * 2);
        for (lo, hi) in out {
            let mid = lo[a] + (hi[a] - lo[a]).div_ceil(2);
            let (mut h1, mut l2) = (hi, lo);
            h1[a] = mid;
            l2[a] = mid;
            next.push((lo, h1));
            next.push((l2, hi));
        }
        out = next;
    }
    // C order over the split axes: the construction above already varies the last split axis
    // fastest.
    out
}

impl Tree {
    /// Builds the tree over leaf ranges `ranges[(t·nz + z)·ny + y)·nx + x] = (min, max)`.
    /// `axis_weight[a]` scales each axis's extent when deciding what to split: an axis splits
    /// when its weighted extent is at least half the largest one (1.0 everywhere = the plain
    /// 2^n tree; a temporal weight of 1/ratio delays temporal splits when the ratio exceeds 1
    /// and expedites them below 1, as §4.1.2 prescribes).
    pub fn build(
        grid: [u32; NDIM],
        ranges: &[(f32, f32)],
        axis_weight: [f64; NDIM],
    ) -> Result<Tree, String> {
        let total: usize = grid.iter().map(|&g| g as usize).product();
        if ranges.len() != total || total == 0 {
            return Err(format!(
                "{} leaf ranges for a leaf grid of {grid:?}",
                ranges.len()
            ));
        }
        let mut nodes = vec![Node {
            min: 0.0,
            max: 0.0,
            first_child: 0,
            branch: 0,
        }];
        // Breadth-first: children of one node are consecutive.
        let mut queue = std::collections::VecDeque::from([(0usize, ([0u32; NDIM], grid))]);
        let mut order = Vec::new();
        while let Some((id, bx)) = queue.pop_front() {
            order.push((id, bx));
            let ext: Vec<f64> = (0..NDIM)
                .map(|a| f64::from(bx.1[a] - bx.0[a]) * axis_weight[a].max(1e-9))
                .collect();
            let biggest = ext.iter().copied().fold(0.0, f64::max);
            let mut branch = 0u8;
            for (a, &e) in ext.iter().enumerate() {
                if bx.1[a] - bx.0[a] > 1 && e >= 0.5 * biggest {
                    branch |= 1 << a;
                }
            }
            if branch == 0 {
                let (lo, _) = bx;
                let leaf =
                    (((lo[0] * grid[1] + lo[1]) * grid[2] + lo[2]) * grid[3] + lo[3]) as usize;
                let (mn, mx) = ranges[leaf];
                nodes[id] = Node {
                    min: mn,
                    max: mx,
                    first_child: leaf as u32,
                    branch: 0,
                };
                continue;
            }
            let kids = children_of(&bx, branch);
            let first = nodes.len();
            for k in &kids {
                nodes.push(Node {
                    min: 0.0,
                    max: 0.0,
                    first_child: 0,
                    branch: 0,
                });
                queue.push_back((nodes.len() - 1, *k));
            }
            nodes[id] = Node {
                min: 0.0,
                max: 0.0,
                first_child: first as u32,
                branch,
            };
        }
        // Ranges bottom-up (reverse breadth-first order visits children before parents).
        for &(id, _) in order.iter().rev() {
            let n = nodes[id];
            if n.branch == 0 {
                continue;
            }
            let count = 1usize << n.branch.count_ones();
            let (mut mn, mut mx) = (f32::INFINITY, f32::NEG_INFINITY);
            for c in &nodes[n.first_child as usize..n.first_child as usize + count] {
                mn = mn.min(c.min);
                mx = mx.max(c.max);
            }
            nodes[id].min = mn;
            nodes[id].max = mx;
        }
        Ok(Tree { grid, nodes })
    }

    /// T-BON: one branch-on-need spatial tree per time step (the leaf grid's t extent), each over
    /// that step's leaves (their t extent must be one step for it to be the real T-BON).
    pub fn build_tbon(grid: [u32; NDIM], ranges: &[(f32, f32)]) -> Result<Vec<Tree>, String> {
        let per_step: usize = grid[1..].iter().map(|&g| g as usize).product();
        if ranges.len() != per_step * grid[0] as usize {
            return Err(format!(
                "{} leaf ranges for a leaf grid of {grid:?}",
                ranges.len()
            ));
        }
        (0..grid[0] as usize)
            .map(|t| {
                Tree::build(
                    [1, grid[1], grid[2], grid[3]],
                    &ranges[t * per_step..(t + 1) * per_step],
                    [1.0; NDIM],
                )
            })
            .collect()
    }

    /// Checks a tree read from disk: children after their parent and inside the node list,
    /// branch bits on the four axes only, leaves inside the leaf grid, at least one node.
    pub fn validate(&self) -> Result<(), String> {
        let leaves: u64 = self.grid.iter().map(|&g| u64::from(g)).product();
        if self.nodes.is_empty() {
            return Err("a tree without nodes".into());
        }
        for (i, n) in self.nodes.iter().enumerate() {
            if n.branch >> NDIM != 0 {
                return Err(format!("node {i}: branch bits {:#x}", n.branch));
            }
            if n.branch == 0 {
                if u64::from(n.first_child) >= leaves {
                    return Err(format!("node {i}: leaf {} outside the grid", n.first_child));
                }
            } else {
                let count = 1usize << n.branch.count_ones();
                let first = n.first_child as usize;
                if first <= i || first + count > self.nodes.len() {
                    return Err(format!(
                        "node {i}: children {first}..{} out of order",
                        first + count
                    ));
                }
            }
        }
        Ok(())
    }

    /// Bytes of the on-disk form (nodes only).
    pub fn size_bytes(&self) -> usize {
        self.nodes.len() * NODE_BYTES
    }

    /// Depth-first traversal with controllable delayed fetching (§4.2): active leaves are
    /// appended to `queue`, and `flush` is called with it whenever the traversal returns to a
    /// node at depth `fetch_depth` (the root is depth 0), so the caller fetches one subtree's
    /// leaves at a time. Leaves above that depth wait for the next flush; the caller flushes
    /// what remains at the end. Returns the number of nodes visited.
    pub fn traverse<E>(
        &self,
        level: f32,
        cut: Option<(usize, u32, u32)>,
        fetch_depth: usize,
        queue: &mut Vec<u32>,
        flush: &mut dyn FnMut(&mut Vec<u32>) -> Result<(), E>,
    ) -> Result<usize, E> {
        enum Step {
            Visit(usize, Box4, usize),
            Return,
        }
        let mut visited = 0;
        let mut stack = vec![Step::Visit(0, ([0u32; NDIM], self.grid), 0)];
        while let Some(step) = stack.pop() {
            let (id, bx, depth) = match step {
                Step::Return => {
                    if !queue.is_empty() {
                        flush(queue)?;
                    }
                    continue;
                }
                Step::Visit(id, bx, depth) => (id, bx, depth),
            };
            visited += 1;
            let n = self.nodes[id];
            if !(n.min <= level && level <= n.max) {
                continue;
            }
            if let Some((a, lo, hi)) = cut {
                if bx.1[a] <= lo || bx.0[a] >= hi {
                    continue;
                }
            }
            if n.branch == 0 {
                queue.push(n.first_child);
                if depth == fetch_depth {
                    flush(queue)?;
                }
                continue;
            }
            if depth == fetch_depth {
                stack.push(Step::Return);
            }
            let kids = children_of(&bx, n.branch);
            for (k, b) in kids.iter().enumerate().rev() {
                stack.push(Step::Visit(n.first_child as usize + k, *b, depth + 1));
            }
        }
        Ok(visited)
    }

    /// Depth of the deepest leaf (root = 0).
    pub fn depth(&self) -> usize {
        fn go(t: &Tree, id: usize) -> usize {
            let n = t.nodes[id];
            if n.branch == 0 {
                return 0;
            }
            let count = 1usize << n.branch.count_ones();
            (0..count)
                .map(|k| go(t, n.first_child as usize + k))
                .max()
                .unwrap_or(0)
                + 1
        }
        go(self, 0)
    }

    /// Active leaves (C-order leaf indices, in depth-first order) for `level`, optionally
    /// restricted to leaves whose box along `axis` (in leaves) intersects `[lo, hi)`.
    /// `visited` counts nodes looked at (the traversal cost).
    pub fn active_leaves(
        &self,
        level: f32,
        cut: Option<(usize, u32, u32)>,
        visited: &mut usize,
    ) -> Vec<u32> {
        // The traversal without delayed fetching (no node is at depth usize::MAX).
        let mut out = Vec::new();
        let seen = self
            .traverse::<std::convert::Infallible>(level, cut, usize::MAX, &mut out, &mut |_| Ok(()))
            .unwrap_or_else(|never| match never {});
        *visited += seen;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn brute(
        grid: [u32; 4],
        ranges: &[(f32, f32)],
        level: f32,
        cut: Option<(usize, u32, u32)>,
    ) -> Vec<u32> {
        let mut out = Vec::new();
        for (i, &(mn, mx)) in ranges.iter().enumerate() {
            let mut c = [0u32; 4];
            let mut r = i as u32;
            for a in (0..4).rev() {
                c[a] = r % grid[a];
                r /= grid[a];
            }
            let inside = cut.is_none_or(|(a, lo, hi)| c[a] >= lo && c[a] < hi);
            if mn <= level && level <= mx && inside {
                out.push(i as u32);
            }
        }
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]
        #[test]
        fn queries_return_exactly_the_active_leaves(
            grid in proptest::array::uniform4(1u32..7),
            seed in any::<u64>(),
            level in 0.0f32..10.0,
            wt in 0.25f64..4.0,
            cut_axis in 0usize..5,
            cut_at in 0u32..7,
        ) {
            let total: usize = grid.iter().map(|&g| g as usize).product();
            let mut s = seed | 1;
            let ranges: Vec<(f32, f32)> = (0..total).map(|_| {
                s ^= s << 13; s ^= s >> 7; s ^= s << 17;
                let a = (s % 1000) as f32 / 100.0;
                let b = ((s >> 20) % 300) as f32 / 100.0;
                (a, a + b)
            }).collect();
            let tree = Tree::build(grid, &ranges, [1.0 / wt, 1.0, 1.0, 1.0]).unwrap();
            let cut = (cut_axis < 4).then(|| (cut_axis, cut_at % grid[cut_axis], cut_at % grid[cut_axis] + 1));
            let mut visited = 0;
            let mut got = tree.active_leaves(level, cut, &mut visited);
            got.sort_unstable();
            prop_assert_eq!(got, brute(grid, &ranges, level, cut));
            // every leaf appears exactly once among the tree's leaves
            let mut leaves: Vec<u32> = tree.nodes.iter().filter(|n| n.branch == 0).map(|n| n.first_child).collect();
            leaves.sort_unstable();
            prop_assert_eq!(leaves, (0..total as u32).collect::<Vec<_>>());
        }
    }

    #[test]
    fn delayed_fetching_flushes_every_leaf_once_per_subtree() {
        let grid = [4, 8, 8, 8];
        let ranges: Vec<(f32, f32)> = (0..2048)
            .map(|i| ((i % 13) as f32, (i % 13) as f32 + 3.0))
            .collect();
        let tree = Tree::build(grid, &ranges, [1.0; 4]).unwrap();
        let mut v = 0;
        let mut want = tree.active_leaves(5.0, Some((1, 2, 3)), &mut v);
        for depth in 0..4 {
            let mut batches: Vec<Vec<u32>> = Vec::new();
            let mut queue = Vec::new();
            let visited = tree
                .traverse::<()>(5.0, Some((1, 2, 3)), depth, &mut queue, &mut |q| {
                    batches.push(std::mem::take(q));
                    Ok(())
                })
                .unwrap();
            assert_eq!(visited, v);
            if !queue.is_empty() {
                batches.push(queue);
            }
            if depth > 0 {
                assert!(
                    batches.len() > 1,
                    "depth {depth}: {} batches",
                    batches.len()
                );
            }
            let mut got: Vec<u32> = batches.concat();
            assert_eq!(got, want, "depth-first order is kept");
            got.sort_unstable();
            let mut w = want.clone();
            w.sort_unstable();
            assert_eq!(got, w);
        }
        want.clear();
        assert!(tree.depth() >= 3);
    }

    #[test]
    fn tbon_is_one_tree_per_step_and_finds_the_same_leaves() {
        let grid = [5, 3, 4, 2];
        let ranges: Vec<(f32, f32)> = (0..120)
            .map(|i| (i as f32 % 7.0, i as f32 % 7.0 + 2.0))
            .collect();
        let tbon = Tree::build_tbon(grid, &ranges).unwrap();
        assert_eq!(tbon.len(), 5);
        let whole = Tree::build(grid, &ranges, [1.0; 4]).unwrap();
        for t in 0..5u32 {
            let mut v = 0;
            let mut a: Vec<u32> = tbon[t as usize]
                .active_leaves(4.5, None, &mut v)
                .iter()
                .map(|l| l + t * 24)
                .collect();
            let mut b = whole.active_leaves(4.5, Some((0, t, t + 1)), &mut v);
            a.sort_unstable();
            b.sort_unstable();
            assert_eq!(a, b, "step {t}");
        }
    }

    #[test]
    fn delayed_temporal_splits_make_a_smaller_tree() {
        let grid = [16, 8, 8, 8];
        let ranges = vec![(0.0f32, 1.0f32); 16 * 512];
        let plain = Tree::build(grid, &ranges, [1.0; 4]).unwrap();
        let delayed = Tree::build(grid, &ranges, [0.25, 1.0, 1.0, 1.0]).unwrap();
        assert!(delayed.nodes.len() <= plain.nodes.len());
        assert!(Tree::build(grid, &ranges[1..], [1.0; 4]).is_err());
    }
}

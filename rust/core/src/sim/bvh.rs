//! Bounding volume hierarchy over the scene's primitives (binary, binned surface area
//! heuristic; a median split where the heuristic finds no split).
//!
//! Built once per town; each ray visits only the boxes along its path, so a scan of 65k rays
//! through a town of thousands of objects costs a few dozen box tests per ray.

use crate::sim::shapes::Aabb;

/// Primitives per leaf at most.
const LEAF_SIZE: usize = 2;
/// Bins per axis of the surface area heuristic.
const SAH_BINS: usize = 16;
/// Traversal stack depth. The SAH may split unevenly, so the build falls back to median
/// splits below MAX_SAH_DEPTH levels: the tree stays shallower than this.
pub const MAX_DEPTH: usize = 96;
const MAX_SAH_DEPTH: usize = 32;

#[derive(Clone, Copy, Debug)]
struct Node {
    bounds: Aabb,
    /// Leaf: first index into `order`; internal: index of the right child (left is next).
    start_or_right: u32,
    /// Leaf: number of primitives (> 0); internal: 0.
    count: u32,
}

/// A flattened BVH; `order` lists primitive indices leaf by leaf.
#[derive(Clone, Debug, Default)]
pub struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

impl Bvh {
    /// Build over the bounds of primitives `0 .. bounds.len()`.
    pub fn build(bounds: &[Aabb]) -> Bvh {
        let mut order: Vec<u32> = (0..bounds.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * bounds.len().max(1));
        if !bounds.is_empty() {
            build_node(bounds, &mut order, 0, bounds.len(), &mut nodes, 0);
        }
        Bvh { nodes, order }
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Visit the primitives whose boxes the ray enters before the current limit.
    ///
    /// `visit(index, t_limit) -> Option<t>` tests one primitive and returns the parameter of
    /// a hit closer than `t_limit`; the closest hit so far shrinks the limit. Returns the
    /// closest `(t, index)`.
    pub fn closest<F>(
        &self,
        origin: &[f64; 3],
        dir: &[f64; 3],
        t_max: f64,
        mut visit: F,
    ) -> Option<(f64, u32)>
    where
        F: FnMut(u32, f64) -> Option<f64>,
    {
        if self.nodes.is_empty() {
            return None;
        }
        let inv = [
            safe_inverse(dir[0]),
            safe_inverse(dir[1]),
            safe_inverse(dir[2]),
        ];
        let mut best: Option<(f64, u32)> = None;
        let mut limit = t_max;
        // (node, entry parameter): a node's box is tested once, when its parent is expanded
        let mut stack = [(0_u32, 0.0_f64); MAX_DEPTH];
        stack[0] = (0, self.nodes[0].bounds.entry(origin, &inv, limit)?);
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let (index, t_entry) = stack[top];
            if t_entry >= limit {
                continue; // a closer hit was found after this node was pushed
            }
            let node = &self.nodes[index as usize];
            if node.count > 0 {
                let start = node.start_or_right as usize;
                for &prim in &self.order[start..start + node.count as usize] {
                    if let Some(t) = visit(prim, limit) {
                        if t < limit {
                            limit = t;
                            best = Some((t, prim));
                        }
                    }
                }
            } else if top + 2 <= MAX_DEPTH {
                let left = index + 1;
                let right = node.start_or_right;
                // visit the nearer child first so that its hits prune the farther one
                let tl = self.nodes[left as usize].bounds.entry(origin, &inv, limit);
                let tr = self.nodes[right as usize].bounds.entry(origin, &inv, limit);
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b {
                            ((left, a), (right, b))
                        } else {
                            ((right, b), (left, a))
                        };
                        stack[top] = far;
                        stack[top + 1] = near;
                        top += 2;
                    }
                    (Some(a), None) => {
                        stack[top] = (left, a);
                        top += 1;
                    }
                    (None, Some(b)) => {
                        stack[top] = (right, b);
                        top += 1;
                    }
                    (None, None) => {}
                }
            }
        }
        best
    }
}

/// 1 / v, with zero replaced by a tiny value of the same sign, so that slab tests never
/// meet 0 * inf (NaN) and plain comparisons suffice.
#[inline]
fn safe_inverse(v: f64) -> f64 {
    const TINY: f64 = 1e-300;
    if v.abs() < TINY {
        1.0 / TINY.copysign(v)
    } else {
        1.0 / v
    }
}

fn build_node(
    bounds: &[Aabb],
    order: &mut [u32],
    start: usize,
    end: usize,
    nodes: &mut Vec<Node>,
    depth: usize,
) -> usize {
    let slice = &mut order[start..end];
    let mut node_bounds = Aabb::EMPTY;
    let mut centroid_bounds = Aabb::EMPTY;
    for &i in slice.iter() {
        let b = &bounds[i as usize];
        node_bounds = node_bounds.union(b);
        let c = b.centroid();
        centroid_bounds = centroid_bounds.union(&Aabb { min: c, max: c });
    }
    let index = nodes.len();
    nodes.push(Node {
        bounds: node_bounds,
        start_or_right: start as u32,
        count: (end - start) as u32,
    });
    if end - start <= LEAF_SIZE {
        return index;
    }
    let split = start + sah_split(bounds, slice, &centroid_bounds, depth < MAX_SAH_DEPTH);
    build_node(bounds, order, start, split, nodes, depth + 1);
    let right = build_node(bounds, order, split, end, nodes, depth + 1);
    nodes[index].start_or_right = right as u32;
    nodes[index].count = 0;
    index
}

fn surface(b: &Aabb) -> f64 {
    let d = [
        (b.max[0] - b.min[0]).max(0.0),
        (b.max[1] - b.min[1]).max(0.0),
        (b.max[2] - b.min[2]).max(0.0),
    ];
    d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
}

/// Reorder `slice` and return the size of its left part: the binned-SAH split of lowest
/// cost over the three axes, or the median along the widest axis if no bin split is
/// possible (all centroids in one bin). Both parts are never empty.
fn sah_split(bounds: &[Aabb], slice: &mut [u32], centroids: &Aabb, use_sah: bool) -> usize {
    let n = slice.len();
    let mut best: Option<(f64, usize, f64)> = None; // (cost, axis, threshold)
    for axis in (0..3).filter(|_| use_sah) {
        let (lo, hi) = (centroids.min[axis], centroids.max[axis]);
        if hi - lo <= 1e-12 {
            continue;
        }
        let scale = SAH_BINS as f64 / (hi - lo);
        let bin_of = |i: u32| {
            let c = bounds[i as usize].centroid()[axis];
            (((c - lo) * scale) as usize).min(SAH_BINS - 1)
        };
        let mut count = [0_usize; SAH_BINS];
        let mut bin_bounds = [Aabb::EMPTY; SAH_BINS];
        for &i in slice.iter() {
            let b = bin_of(i);
            count[b] += 1;
            bin_bounds[b] = bin_bounds[b].union(&bounds[i as usize]);
        }
        // costs of splitting after bin k: left = bins 0..=k, right = k+1..
        let mut right_area = [0.0_f64; SAH_BINS];
        let mut right_count = [0_usize; SAH_BINS];
        let (mut acc, mut cnt) = (Aabb::EMPTY, 0);
        for k in (1..SAH_BINS).rev() {
            acc = acc.union(&bin_bounds[k]);
            cnt += count[k];
            right_area[k] = surface(&acc);
            right_count[k] = cnt;
        }
        let (mut left, mut left_n) = (Aabb::EMPTY, 0);
        for k in 0..SAH_BINS - 1 {
            left = left.union(&bin_bounds[k]);
            left_n += count[k];
            let right_n = right_count[k + 1];
            if left_n == 0 || right_n == 0 {
                continue;
            }
            let cost = surface(&left) * left_n as f64 + right_area[k + 1] * right_n as f64;
            if best.is_none_or(|b| cost < b.0) {
                best = Some((cost, axis, lo + (k + 1) as f64 / scale));
            }
        }
    }
    if let Some((_, axis, threshold)) = best {
        let mut left = 0;
        for j in 0..n {
            if bounds[slice[j] as usize].centroid()[axis] < threshold {
                slice.swap(j, left);
                left += 1;
            }
        }
        if left > 0 && left < n {
            return left;
        }
    }
    let extent = [
        centroids.max[0] - centroids.min[0],
        centroids.max[1] - centroids.min[1],
        centroids.max[2] - centroids.min[2],
    ];
    let axis = (0..3)
        .max_by(|&a, &b| extent[a].total_cmp(&extent[b]))
        .unwrap_or(0);
    let mid = n / 2;
    slice.select_nth_unstable_by(mid, |&a, &b| {
        bounds[a as usize].centroid()[axis].total_cmp(&bounds[b as usize].centroid()[axis])
    });
    mid
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(x: f64) -> Aabb {
        Aabb {
            min: [x, -0.5, -0.5],
            max: [x + 1.0, 0.5, 0.5],
        }
    }

    #[test]
    fn closest_of_many_along_a_ray() {
        let bounds: Vec<Aabb> = (0..100).map(|i| cube(3.0 * i as f64 + 2.0)).collect();
        let bvh = Bvh::build(&bounds);
        let mut visited = 0;
        let hit = bvh.closest(&[0.0, 0.0, 0.0], &[1.0, 0.0, 0.0], 1e9, |i, lim| {
            visited += 1;
            bounds[i as usize].entry(&[0.0, 0.0, 0.0], &[1.0, f64::INFINITY, f64::INFINITY], lim)
        });
        assert_eq!(hit.map(|h| h.1), Some(0));
        assert!(visited < 20, "visited {visited} leaves' primitives");
    }

    #[test]
    fn empty_bvh_hits_nothing() {
        let bvh = Bvh::build(&[]);
        assert!(bvh
            .closest(&[0.0; 3], &[1.0, 0.0, 0.0], 1.0, |_, _| Some(0.5))
            .is_none());
    }
}

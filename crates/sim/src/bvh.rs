//! A bounding-volume hierarchy over solid shapes, for closest-hit ray queries and point
//! containment.
//!
//! Built top-down with the binned surface-area heuristic, leaves holding at most
//! [`LEAF_SIZE`] shapes; stored flat, the first child right after its parent.
//! Traversal visits the nearer child first and prunes boxes beyond the closest hit so far.

use crate::geometry::{Aabb, Hit, Ray, Shape, Vec3};

/// Most shapes in a leaf.
pub const LEAF_SIZE: usize = 2;

#[derive(Debug, Clone)]
struct Node {
    bounds: Aabb,
    /// Leaf: first shape index; inner: index of the second child (the first follows the node).
    index: u32,
    /// Leaf: shape count (> 0); inner: 0.
    count: u32,
}

/// A BVH over shapes; queries return the index of the shape hit in the input order.
#[derive(Debug, Clone)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Shape indices in leaf order.
    order: Vec<u32>,
    shapes: Vec<Shape>,
}

impl Bvh {
    /// Builds the hierarchy.
    pub fn new(shapes: Vec<Shape>) -> Self {
        let mut order: Vec<u32> = (0..shapes.len() as u32).collect();
        let bounds: Vec<Aabb> = shapes.iter().map(Shape::bounds).collect();
        let mut nodes = Vec::with_capacity(2 * shapes.len().max(1));
        if !shapes.is_empty() {
            build(&mut nodes, &mut order, &bounds, 0, shapes.len());
        }
        Self {
            nodes,
            order,
            shapes,
        }
    }

    /// The shapes, in input order.
    pub fn shapes(&self) -> &[Shape] {
        &self.shapes
    }

    /// The closest hit before `t_max`, with the index of the shape.
    pub fn intersect(&self, ray: &Ray, t_max: f32) -> Option<(usize, Hit)> {
        let root = self.nodes.first()?;
        let mut best: Option<(usize, Hit)> = None;
        let mut limit = t_max;
        // (node, entry distance); each box is tested once, when its parent is opened.
        let mut stack = [(0u32, 0.0f32); 64];
        let mut top = 0;
        if let Some(t) = root.bounds.hit_within(ray, limit) {
            stack[0] = (0, t);
            top = 1;
        }
        while top > 0 {
            top -= 1;
            let (index, entry) = stack[top];
            if entry >= limit {
                continue;
            }
            let node = &self.nodes[index as usize];
            if node.count > 0 {
                let start = node.index as usize;
                for &s in &self.order[start..start + node.count as usize] {
                    if let Some(hit) = self.shapes[s as usize].intersect(ray, limit) {
                        limit = hit.t;
                        best = Some((s as usize, hit));
                    }
                }
                continue;
            }
            let first = index + 1;
            let second = node.index;
            let d1 = self.nodes[first as usize].bounds.hit_within(ray, limit);
            let d2 = self.nodes[second as usize].bounds.hit_within(ray, limit);
            // Push the farther child first so the nearer is opened first.
            let mut push = |node: u32, t: f32| {
                if top < stack.len() {
                    stack[top] = (node, t);
                    top += 1;
                }
            };
            match (d1, d2) {
                (Some(a), Some(b)) => {
                    if a <= b {
                        push(second, b);
                        push(first, a);
                    } else {
                        push(first, a);
                        push(second, b);
                    }
                }
                (Some(a), None) => push(first, a),
                (None, Some(b)) => push(second, b),
                (None, None) => {}
            }
        }
        best
    }

    /// Whether `p` is inside any solid (more than `margin` metres deep).
    pub fn contains(&self, p: &Vec3, margin: f32) -> bool {
        if self.nodes.is_empty() {
            return false;
        }
        let mut stack = vec![0u32];
        while let Some(i) = stack.pop() {
            let node = &self.nodes[i as usize];
            if !node.bounds.contains(p) {
                continue;
            }
            if node.count > 0 {
                let start = node.index as usize;
                if self.order[start..start + node.count as usize]
                    .iter()
                    .any(|&s| self.shapes[s as usize].contains(p, margin))
                {
                    return true;
                }
            } else {
                stack.push(i + 1);
                stack.push(node.index);
            }
        }
        false
    }
}

/// Number of bins of the surface-area-heuristic split search.
const SAH_BINS: usize = 12;
/// Cost of testing one shape relative to one box, for the SAH.
const SHAPE_COST: f32 = 1.5;

fn surface_area(b: &Aabb) -> f32 {
    let e = (b.max - b.min).sup(&Vec3::zeros());
    2.0 * (e.x * e.y + e.y * e.z + e.z * e.x)
}

fn build(
    nodes: &mut Vec<Node>,
    order: &mut [u32],
    bounds: &[Aabb],
    start: usize,
    end: usize,
) -> usize {
    let node_index = nodes.len();
    let node_bounds = order[start..end]
        .iter()
        .fold(Aabb::empty(), |acc, &i| acc.union(&bounds[i as usize]));
    nodes.push(Node {
        bounds: node_bounds,
        index: start as u32,
        count: (end - start) as u32,
    });
    let n = end - start;
    if n <= 1 {
        return node_index;
    }
    let centroids = order[start..end].iter().fold(Aabb::empty(), |acc, &i| {
        let c = bounds[i as usize].centre();
        acc.union(&Aabb { min: c, max: c })
    });
    // Binned SAH (Wald 2007): the split plane minimising
    // area(left)·count(left) + area(right)·count(right), over SAH_BINS bins per axis.
    let mut best: Option<(f32, usize, f32)> = None; // (cost, axis, plane)
    for axis in 0..3 {
        let (lo, hi) = (centroids.min[axis], centroids.max[axis]);
        if hi - lo <= 1e-6 {
            continue;
        }
        let mut bin_bounds = [Aabb::empty(); SAH_BINS];
        let mut bin_counts = [0usize; SAH_BINS];
        let bin_of = |c: f32| (((c - lo) / (hi - lo) * SAH_BINS as f32) as usize).min(SAH_BINS - 1);
        for &i in &order[start..end] {
            let b = bin_of(bounds[i as usize].centre()[axis]);
            bin_counts[b] += 1;
            bin_bounds[b] = bin_bounds[b].union(&bounds[i as usize]);
        }
        for split in 1..SAH_BINS {
            let (mut lb, mut lc, mut rb, mut rc) = (Aabb::empty(), 0, Aabb::empty(), 0);
            for b in 0..split {
                lb = lb.union(&bin_bounds[b]);
                lc += bin_counts[b];
            }
            for b in split..SAH_BINS {
                rb = rb.union(&bin_bounds[b]);
                rc += bin_counts[b];
            }
            if lc == 0 || rc == 0 {
                continue;
            }
            let cost = surface_area(&lb) * lc as f32 + surface_area(&rb) * rc as f32;
            if best.is_none_or(|(c, _, _)| cost < c) {
                best = Some((cost, axis, lo + (hi - lo) * split as f32 / SAH_BINS as f32));
            }
        }
    }
    let leaf_cost = surface_area(&node_bounds) * n as f32 * SHAPE_COST;
    let mid = match best {
        Some((cost, axis, plane))
            if n > LEAF_SIZE || cost + surface_area(&node_bounds) < leaf_cost =>
        {
            let slice = &mut order[start..end];
            let mut left = 0;
            for k in 0..slice.len() {
                if bounds[slice[k] as usize].centre()[axis] < plane {
                    slice.swap(left, k);
                    left += 1;
                }
            }
            start + left.clamp(1, n - 1)
        }
        // All centroids coincide but too many shapes for one leaf: split the list in half.
        None if n > LEAF_SIZE => start + n / 2,
        _ => return node_index,
    };
    build(nodes, order, bounds, start, mid);
    let second = build(nodes, order, bounds, mid, end);
    nodes[node_index].index = second as u32;
    nodes[node_index].count = 0;
    node_index
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random_scene(seed: u64, n: usize) -> Vec<Shape> {
        let mut rng = Rng::new(seed);
        (0..n)
            .map(|i| {
                let c = Vec3::new(
                    rng.range(-5.0, 5.0) as f32,
                    rng.range(-5.0, 5.0) as f32,
                    rng.range(0.0, 3.0) as f32,
                );
                let s = rng.range(0.05, 0.6) as f32;
                if i % 3 == 0 {
                    Shape::Cylinder {
                        centre_xy: [c.x, c.y],
                        radius: s,
                        z_min: c.z,
                        z_max: c.z + 2.0 * s,
                    }
                } else {
                    Shape::Cuboid(Aabb {
                        min: c,
                        max: c + Vec3::new(s, 0.7 * s, 1.3 * s),
                    })
                }
            })
            .collect()
    }

    /// The BVH finds the same closest hit as testing every shape, on 2000 random rays.
    #[test]
    fn matches_brute_force() {
        let shapes = random_scene(3, 300);
        let bvh = Bvh::new(shapes.clone());
        let mut rng = Rng::new(9);
        let mut hits = 0;
        for _ in 0..2000 {
            let o = Vec3::new(
                rng.range(-6.0, 6.0) as f32,
                rng.range(-6.0, 6.0) as f32,
                rng.range(-1.0, 4.0) as f32,
            );
            let d = Vec3::new(
                rng.normal() as f32,
                rng.normal() as f32,
                rng.normal() as f32,
            );
            let ray = Ray::new(o, d);
            let brute = shapes
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.intersect(&ray, f32::INFINITY).map(|h| (i, h)))
                .min_by(|a, b| a.1.t.total_cmp(&b.1.t));
            let fast = bvh.intersect(&ray, f32::INFINITY);
            assert_eq!(brute.map(|b| b.1.t), fast.map(|f| f.1.t));
            hits += usize::from(fast.is_some());
        }
        assert!(hits > 200, "{hits}");
    }

    /// Containment agrees with testing every shape.
    #[test]
    fn containment_matches_brute_force() {
        let shapes = random_scene(4, 200);
        let bvh = Bvh::new(shapes.clone());
        let mut rng = Rng::new(5);
        for _ in 0..5000 {
            let p = Vec3::new(
                rng.range(-6.0, 6.0) as f32,
                rng.range(-6.0, 6.0) as f32,
                rng.range(-1.0, 4.0) as f32,
            );
            assert_eq!(
                bvh.contains(&p, 0.0),
                shapes.iter().any(|s| s.contains(&p, 0.0))
            );
        }
    }
}

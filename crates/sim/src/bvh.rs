//! A bounding-volume hierarchy over solid shapes, for closest-hit ray queries and point
//! containment.
//!
//! Built top-down by splitting at the median centroid along the longest axis of the centroid
//! bounds, down to leaves of at most [`LEAF_SIZE`] shapes; stored flat, children after parents.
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
        if self.nodes.is_empty() {
            return None;
        }
        let mut best: Option<(usize, Hit)> = None;
        let mut limit = t_max;
        let mut stack = [0u32; 64];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if node.bounds.hit_within(ray, limit).is_none() {
                continue;
            }
            if node.count > 0 {
                let start = node.index as usize;
                for &s in &self.order[start..start + node.count as usize] {
                    if let Some(hit) = self.shapes[s as usize].intersect(ray, limit) {
                        limit = hit.t;
                        best = Some((s as usize, hit));
                    }
                }
            } else {
                let first = stack[top] + 1;
                let second = node.index;
                let d1 = self.nodes[first as usize].bounds.hit_within(ray, limit);
                let d2 = self.nodes[second as usize].bounds.hit_within(ray, limit);
                // Push the farther child first so the nearer is visited first.
                match (d1, d2) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b {
                            (first, second)
                        } else {
                            (second, first)
                        };
                        if top + 2 <= stack.len() {
                            stack[top] = far;
                            stack[top + 1] = near;
                            top += 2;
                        }
                    }
                    (Some(_), None) => {
                        stack[top] = first;
                        top += 1;
                    }
                    (None, Some(_)) => {
                        stack[top] = second;
                        top += 1;
                    }
                    (None, None) => {}
                }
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
    if end - start <= LEAF_SIZE {
        return node_index;
    }
    let centroids = order[start..end].iter().fold(Aabb::empty(), |acc, &i| {
        let c = bounds[i as usize].centre();
        acc.union(&Aabb { min: c, max: c })
    });
    let extent = centroids.max - centroids.min;
    let axis = if extent.x >= extent.y && extent.x >= extent.z {
        0
    } else if extent.y >= extent.z {
        1
    } else {
        2
    };
    let mid = (start + end) / 2;
    order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
        bounds[a as usize].centre()[axis].total_cmp(&bounds[b as usize].centre()[axis])
    });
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

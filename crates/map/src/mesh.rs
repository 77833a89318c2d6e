//! Triangle meshes of a signed distance field by marching cubes.
//!
//! Conventions: a field is sampled at voxel centres, voxel `v` (integer coordinates) at
//! `(v + ½) · voxel_size_m`; a value below zero is inside (behind the observed surface), zero
//! or above is outside. Triangles wind counter-clockwise seen from outside, so their normals
//! (right-hand rule) point out of the surface, towards the cameras that saw it.
//!
//! The case table is derived here rather than typed in: on each cube face the crossing edges
//! are paired so that the surface separates the face's inside corners (the rule depends on the
//! face's four signs alone, so the two cubes that share a face cut it the same way and the
//! mesh has no cracks); the pairs chain into closed polygons, which are cut into triangle fans.
//! Every cube with a sign change yields closed polygons whose edges are each crossed once.
//! Vertices on an edge shared by neighbouring cubes are shared, so a closed surface comes out
//! watertight (every edge of the mesh in two triangles).

use std::sync::OnceLock;

use rustc_hash::FxHashMap as HashMap;

/// Corner `c` of the unit cube: bit 0 is x, bit 1 y, bit 2 z.
#[inline]
fn corner(c: usize) -> [i32; 3] {
    [(c & 1) as i32, (c >> 1 & 1) as i32, (c >> 2 & 1) as i32]
}

/// The two corners of each edge (`e = 4 · axis + k`: the k-th corner, in increasing order,
/// with that axis bit clear, and that corner with the bit set).
const EDGE_CORNERS: [(usize, usize); 12] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (1, 3),
    (4, 6),
    (5, 7),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

/// The edge joining corners `a` and `b` (which differ in one bit).
fn edge_between(a: usize, b: usize) -> usize {
    let (lo, hi) = (a.min(b), a.max(b));
    let axis = (hi ^ lo).trailing_zeros() as usize;
    (0..4)
        .map(|k| 4 * axis + k)
        .find(|&e| EDGE_CORNERS[e] == (lo, hi))
        .unwrap_or(4 * axis)
}

/// The triangles of each of the 256 sign cases (bit `c` set: corner `c` inside), as edge
/// triples wound as the module documentation says.
fn case_table() -> &'static [Vec<[u8; 3]>; 256] {
    static TABLE: OnceLock<[Vec<[u8; 3]>; 256]> = OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(case_triangles))
}

/// The four corners of each face, counter-clockwise seen from outside the cube.
fn face_cycles() -> [[usize; 4]; 6] {
    std::array::from_fn(|f| {
        let (axis, side) = (f / 2, f % 2);
        let (u, w) = ((axis + 1) % 3, (axis + 2) % 3);
        let at = |du: usize, dw: usize| side << axis | du << u | dw << w;
        // (u, w) is right-handed about +axis: this order is counter-clockwise seen from +axis.
        let ccw = [at(0, 0), at(1, 0), at(1, 1), at(0, 1)];
        if side == 1 {
            ccw
        } else {
            [ccw[0], ccw[3], ccw[2], ccw[1]]
        }
    })
}

fn case_triangles(case: usize) -> Vec<[u8; 3]> {
    let inside = |c: usize| case >> c & 1 == 1;
    // links[e]: the crossing edge that the surface's boundary reaches from edge e, on the
    // face where e runs (counter-clockwise) from an inside to an outside corner: back over the
    // inside corners, the edge entering them from outside. Every crossing edge runs in → out
    // on exactly one of its two faces, so each has one link out and one in.
    let mut links = [usize::MAX; 12];
    for cycle in face_cycles() {
        for j in 0..4 {
            let (a, b) = (cycle[j], cycle[(j + 1) % 4]);
            if !inside(a) || inside(b) {
                continue;
            }
            let mut i = j;
            while inside(cycle[(i + 3) % 4]) {
                i = (i + 3) % 4;
            }
            let prev = (i + 3) % 4;
            links[edge_between(a, b)] = edge_between(cycle[prev], cycle[i]);
        }
    }
    let mut triangles = Vec::new();
    let mut seen = [false; 12];
    for start in 0..12 {
        if links[start] == usize::MAX || seen[start] {
            continue;
        }
        let mut polygon = Vec::new();
        let mut e = start;
        while !seen[e] && e != usize::MAX {
            seen[e] = true;
            polygon.push(e as u8);
            e = links[e];
        }
        // The chain runs with the inside on its right-hand normal: reversed fans face out.
        for i in 1..polygon.len().saturating_sub(1) {
            triangles.push([polygon[0], polygon[i + 1], polygon[i]]);
        }
    }
    triangles
}

/// A triangle mesh.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, world frame, metres.
    pub positions: Vec<[f32; 3]>,
    /// Unit vertex normals (area-weighted means of the faces around each vertex), pointing
    /// out of the surface.
    pub normals: Vec<[f32; 3]>,
    /// Triangles as vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Number of vertices.
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }
}

/// Extracts the zero level set of a field by marching cubes.
///
/// `corners` lists voxels (in any order; each once) to use as the lowest corner of a cube;
/// `sample(v)` is the field at voxel `v`, `None` where it is unknown: a cube with an unknown
/// corner makes no triangles. The result does not depend on the order of `corners`: vertices
/// are numbered by the cube and edge they lie on.
pub fn marching_cubes<F>(corners: &[[i32; 3]], voxel_size_m: f32, sample: F) -> Mesh
where
    F: Fn([i32; 3]) -> Option<f32>,
{
    let table = case_table();
    let mut cubes: Vec<[i32; 3]> = corners.to_vec();
    cubes.sort_unstable();
    cubes.dedup();
    // An edge is keyed by its lower voxel and axis.
    let mut vertex_of: HashMap<([i32; 3], u8), u32> = HashMap::default();
    let mut mesh = Mesh::default();
    let add = |a: [i32; 3], b: [i32; 3]| [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
    for &base in &cubes {
        let mut values = [0.0f32; 8];
        let mut known = true;
        for (c, value) in values.iter_mut().enumerate() {
            match sample(add(base, corner(c))) {
                Some(v) if v.is_finite() => *value = v,
                _ => {
                    known = false;
                    break;
                }
            }
        }
        if !known {
            continue;
        }
        let case = (0..8).fold(0usize, |acc, c| acc | usize::from(values[c] < 0.0) << c);
        let triangles = &table[case];
        if triangles.is_empty() {
            continue;
        }
        let mut edge_vertex = [u32::MAX; 12];
        for tri in triangles {
            let mut ids = [0u32; 3];
            for (slot, &e) in ids.iter_mut().zip(tri) {
                let e = usize::from(e);
                if edge_vertex[e] == u32::MAX {
                    let (a, b) = EDGE_CORNERS[e];
                    let from = add(base, corner(a));
                    let key = (from, (e / 4) as u8);
                    let next_id = mesh.positions.len() as u32;
                    let id = *vertex_of.entry(key).or_insert(next_id);
                    if id == next_id {
                        let (va, vb) = (values[a], values[b]);
                        // va < 0 ≤ vb or the reverse: the denominator is not zero.
                        let t = (va / (va - vb)).clamp(0.0, 1.0);
                        let to = add(base, corner(b));
                        let p: [f32; 3] = std::array::from_fn(|k| {
                            let x = from[k] as f32 + t * (to[k] - from[k]) as f32;
                            (x + 0.5) * voxel_size_m
                        });
                        mesh.positions.push(p);
                    }
                    edge_vertex[e] = id;
                }
                *slot = edge_vertex[e];
            }
            // Degenerate triangles (two corners on the level set) are dropped.
            if ids[0] != ids[1] && ids[1] != ids[2] && ids[0] != ids[2] {
                mesh.triangles.push(ids);
            }
        }
    }
    mesh.normals = vertex_normals(&mesh.positions, &mesh.triangles);
    mesh
}

/// Area-weighted vertex normals, unit length (zero for a vertex of degenerate faces only).
fn vertex_normals(positions: &[[f32; 3]], triangles: &[[u32; 3]]) -> Vec<[f32; 3]> {
    let mut sums = vec![[0.0f32; 3]; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        for &i in t {
            for k in 0..3 {
                sums[i as usize][k] += n[k];
            }
        }
    }
    sums.iter()
        .map(|n| {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if len > 0.0 {
                n.map(|x| x / len)
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The edge table lists, for each axis, the corners with that bit clear in increasing
    /// order, each with the bit set.
    #[test]
    fn edge_table_follows_its_rule() {
        for axis in 0..3 {
            let lows: Vec<usize> = (0..8).filter(|c| c >> axis & 1 == 0).collect();
            for (k, &c) in lows.iter().enumerate() {
                assert_eq!(EDGE_CORNERS[4 * axis + k], (c, c | 1 << axis));
            }
        }
    }

    /// Every case: each crossing edge is used by its polygons, and no other edge is.
    #[test]
    fn each_case_uses_exactly_its_crossing_edges() {
        for case in 0..256usize {
            let mut used = [false; 12];
            for tri in &case_table()[case] {
                for &e in tri {
                    used[usize::from(e)] = true;
                }
            }
            for (e, &u) in used.iter().enumerate() {
                let (a, b) = EDGE_CORNERS[e];
                let crossing = (case >> a & 1) != (case >> b & 1);
                assert_eq!(u, crossing, "case {case:#010b} edge {e}");
            }
        }
    }

    /// Every triangle of every case faces the outside corners: its normal has a positive dot
    /// product with the direction from the inside corners' mean to the outside corners'.
    #[test]
    fn triangles_face_outwards() {
        for case in 1..255usize {
            let mean = |want_inside: bool| {
                let cs: Vec<[i32; 3]> = (0..8)
                    .filter(|&c| (case >> c & 1 == 1) == want_inside)
                    .map(corner)
                    .collect();
                let n = cs.len() as f32;
                std::array::from_fn::<f32, 3, _>(|k| {
                    cs.iter().map(|c| c[k] as f32).sum::<f32>() / n
                })
            };
            let (inside, outside) = (mean(true), mean(false));
            let out = [
                outside[0] - inside[0],
                outside[1] - inside[1],
                outside[2] - inside[2],
            ];
            let midpoint = |e: u8| {
                let (a, b) = EDGE_CORNERS[usize::from(e)];
                let (a, b) = (corner(a), corner(b));
                std::array::from_fn::<f32, 3, _>(|k| (a[k] + b[k]) as f32 / 2.0)
            };
            let mut total = [0.0f32; 3];
            for tri in &case_table()[case] {
                let [a, b, c] = tri.map(midpoint);
                let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                total[0] += u[1] * v[2] - u[2] * v[1];
                total[1] += u[2] * v[0] - u[0] * v[2];
                total[2] += u[0] * v[1] - u[1] * v[0];
            }
            let dot: f32 = (0..3).map(|k| total[k] * out[k]).sum();
            // Cases whose inside and outside corners have the same mean (e.g. two opposite
            // corners) have no preferred direction.
            if out.iter().any(|x| x.abs() > 1e-6) {
                assert!(dot > 0.0, "case {case:#010b}: {total:?} against {out:?}");
            }
        }
    }

    fn sphere_mesh(radius_voxels: f32, voxel: f32) -> Mesh {
        let centre = [0.3f32, -0.2, 0.1];
        let n = radius_voxels.ceil() as i32 + 3;
        let mut corners = Vec::new();
        for x in -n..n {
            for y in -n..n {
                for z in -n..n {
                    corners.push([x, y, z]);
                }
            }
        }
        marching_cubes(&corners, voxel, |v| {
            let p: [f32; 3] =
                std::array::from_fn(|k| (v[k] as f32 + 0.5) * voxel - centre[k] * voxel);
            Some((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - radius_voxels * voxel)
        })
    }

    /// A sphere's mesh lies within a tenth of a voxel of the sphere, is closed (each edge in
    /// two triangles, Euler characteristic 2) and its normals point away from the centre.
    #[test]
    fn sphere_is_within_a_tenth_of_a_voxel_and_closed() {
        let voxel = 0.02;
        let radius = 6.3;
        let mesh = sphere_mesh(radius, voxel);
        assert!(
            mesh.triangle_count() > 500,
            "{} triangles",
            mesh.triangle_count()
        );
        let centre = [0.3f32 * voxel, -0.2 * voxel, 0.1 * voxel];
        for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
            let d: [f32; 3] = std::array::from_fn(|k| p[k] - centre[k]);
            let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            assert!(
                (r - radius * voxel).abs() < 0.1 * voxel,
                "vertex {p:?} at radius {r}"
            );
            let radial: f32 = (0..3).map(|k| d[k] / r * n[k]).sum();
            assert!(radial > 0.8, "normal {n:?} at {p:?}");
        }
        let mut edges: HashMap<(u32, u32), u32> = HashMap::default();
        for t in &mesh.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        assert!(
            edges.values().all(|&c| c == 2),
            "an edge not shared by two triangles"
        );
        let euler = mesh.vertex_count() as i64 - edges.len() as i64 + mesh.triangle_count() as i64;
        assert_eq!(euler, 2);
    }

    /// A tilted plane's mesh lies on the plane within a tenth of a voxel (float rounding only:
    /// linear interpolation is exact for a linear field), normals along the plane's.
    #[test]
    fn plane_is_exact() {
        let voxel = 0.05;
        let normal = {
            let n = [0.3f32, -0.5, 0.8];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            n.map(|x| x / len)
        };
        let offset = 0.037f32;
        let sdf = |p: [f32; 3]| (0..3).map(|k| p[k] * normal[k]).sum::<f32>() - offset;
        let mut corners = Vec::new();
        for x in -10..10 {
            for y in -10..10 {
                for z in -10..10 {
                    corners.push([x, y, z]);
                }
            }
        }
        let mesh = marching_cubes(&corners, voxel, |v| {
            Some(sdf(std::array::from_fn(|k| (v[k] as f32 + 0.5) * voxel)))
        });
        assert!(mesh.triangle_count() > 300);
        for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
            assert!(
                sdf(*p).abs() < 1e-3 * voxel,
                "vertex {p:?} off the plane by {}",
                sdf(*p)
            );
            let along: f32 = (0..3).map(|k| n[k] * normal[k]).sum();
            assert!(along > 0.999, "normal {n:?}");
        }
    }

    /// Unknown samples make no triangles; the corner order does not change the mesh.
    #[test]
    fn unknown_corners_are_skipped_and_order_does_not_matter() {
        let corners: Vec<[i32; 3]> = (0..4)
            .flat_map(|x| (0..4).map(move |y| [x, y, 0]))
            .collect();
        let field = |v: [i32; 3]| (v[0] < 3).then_some(v[2] as f32 - 0.5);
        let mesh = marching_cubes(&corners, 1.0, field);
        // Cubes with x = 0, 1 and y = 0..3 (those at x = 2 and 3 read x = 3 or 4): 2 × 4 cubes,
        // two triangles each.
        assert_eq!(mesh.triangle_count(), 16);
        let mut reversed = corners.clone();
        reversed.reverse();
        assert_eq!(marching_cubes(&reversed, 1.0, field), mesh);
    }
}

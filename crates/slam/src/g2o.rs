//! g2o pose-graph files: `VERTEX_SE3:QUAT`, `EDGE_SE3:QUAT`, `FIX`.
//!
//! An edge stores `T_i⁻¹ · T_j` and the 21 upper-triangular entries of its 6×6 information
//! matrix, row by row, for g2o's error `e = [Δt; q_vec]` (the vector part of the error
//! quaternion). pvmap's residual is `r = [ρ; ω] = Log(·)`; near the optimum `Δt ≈ ρ` and
//! `q_vec ≈ ω / 2`, so the information used for optimisation is `S Ω S` with
//! `S = diag(1, 1, 1, ½, ½, ½)`.
//!
//! Vertices may come after the edges that use them; vertices never declared are composed
//! from a chain of edges when possible.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Matrix6, Quaternion, SymmetricEigen, Translation3, UnitQuaternion, Vector6};
use pvmap_core::se3::pose_from_tum;

use crate::error::{Result, SlamError};
use crate::lie::Se3;
use crate::pose_graph::{Edge, PoseGraph, RobustKernel};

/// What to do with an information matrix that is not symmetric positive definite.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InformationPolicy {
    /// Refuse the file, naming the edge.
    Reject,
    /// Replace it by the nearest positive-definite matrix (eigenvalues clamped).
    Repair,
}

/// A graph read from a g2o file, with what is needed to write it back.
#[derive(Debug, Clone, PartialEq)]
pub struct G2oGraph {
    /// The pose graph (information converted to pvmap's tangent).
    pub graph: PoseGraph,
    /// The g2o vertex id of each node.
    pub ids: Vec<i64>,
    /// Each edge's information in g2o's `[Δt; q_vec]` coordinates.
    pub g2o_information: Vec<Matrix6<f64>>,
    /// Edges whose information was repaired.
    pub repaired: usize,
}

fn scale() -> Matrix6<f64> {
    Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 0.5, 0.5, 0.5))
}

/// The nearest symmetric positive-definite matrix: eigenvalues clamped to a small fraction of
/// the largest.
fn nearest_positive_definite(m: &Matrix6<f64>) -> Matrix6<f64> {
    let sym = (m + m.transpose()) * 0.5;
    let eig = SymmetricEigen::new(sym);
    let floor = eig.eigenvalues.max().abs().max(1e-9) * 1e-9;
    let clamped = eig.eigenvalues.map(|l| l.max(floor));
    eig.eigenvectors * Matrix6::from_diagonal(&clamped) * eig.eigenvectors.transpose()
}

/// Parses g2o text; `path` names the source in errors.
pub fn parse_g2o(text: &str, path: &Path, policy: InformationPolicy) -> Result<G2oGraph> {
    let err = |line: usize, message: String| SlamError::Parse {
        path: path.to_path_buf(),
        line,
        message,
    };
    let mut vertices: Vec<(i64, Se3)> = Vec::new();
    let mut edges: Vec<(usize, i64, i64, Se3, Matrix6<f64>)> = Vec::new();
    let mut fixed: Vec<i64> = Vec::new();
    for (n, raw) in text.lines().enumerate() {
        let line_no = n + 1;
        let fields: Vec<&str> = raw.split_whitespace().collect();
        let Some(&tag) = fields.first() else { continue };
        let numbers = |from: usize, count: usize| -> Result<Vec<f64>> {
            if fields.len() != from + count {
                return Err(err(
                    line_no,
                    format!(
                        "{tag} needs {} values, found {}",
                        from + count - 1,
                        fields.len() - 1
                    ),
                ));
            }
            fields[from..]
                .iter()
                .map(|f| match f.parse::<f64>() {
                    Ok(v) if v.is_finite() => Ok(v),
                    _ => Err(err(line_no, format!("{f:?} is not a finite number"))),
                })
                .collect()
        };
        let id = |k: usize| -> Result<i64> {
            fields
                .get(k)
                .and_then(|f| f.parse::<i64>().ok())
                .ok_or_else(|| err(line_no, format!("{tag}: bad vertex id")))
        };
        match tag {
            "VERTEX_SE3:QUAT" => {
                let v = numbers(2, 7)?;
                let pose = pose_from_tum([v[0], v[1], v[2], v[3], v[4], v[5], v[6]])
                    .map_err(|m| err(line_no, m))?;
                vertices.push((id(1)?, pose));
            }
            "EDGE_SE3:QUAT" => {
                let v = numbers(3, 28)?;
                let z = pose_from_tum([v[0], v[1], v[2], v[3], v[4], v[5], v[6]])
                    .map_err(|m| err(line_no, m))?;
                let mut info = Matrix6::zeros();
                let mut k = 7;
                for r in 0..6 {
                    for c in r..6 {
                        info[(r, c)] = v[k];
                        info[(c, r)] = v[k];
                        k += 1;
                    }
                }
                edges.push((line_no, id(1)?, id(2)?, z, info));
            }
            "FIX" => {
                for k in 1..fields.len() {
                    fixed.push(id(k)?);
                }
            }
            t if t.starts_with('#') => {}
            other => {
                return Err(err(
                    line_no,
                    format!("unsupported g2o tag {other:?} (pvmap reads 3D pose graphs)"),
                ))
            }
        }
    }
    let mut index: HashMap<i64, usize> = HashMap::new();
    let mut graph = PoseGraph::default();
    let mut ids = Vec::new();
    for (id, pose) in &vertices {
        if index.insert(*id, graph.poses.len()).is_some() {
            return Err(SlamError::Graph(format!(
                "{}: vertex {id} is declared twice",
                path.display()
            )));
        }
        graph.add_node(*pose, false);
        ids.push(*id);
    }
    // Vertices never declared: compose along edges from known ones, as long as that helps.
    loop {
        let mut added = false;
        for (_, i, j, z, _) in &edges {
            if let (Some(&a), None) = (index.get(i), index.get(j)) {
                let pose = graph.poses[a] * z;
                index.insert(*j, graph.poses.len());
                graph.add_node(pose, false);
                ids.push(*j);
                added = true;
            }
        }
        if !added {
            break;
        }
    }
    for id in &fixed {
        let &n = index.get(id).ok_or_else(|| {
            SlamError::Graph(format!("{}: FIX names unknown vertex {id}", path.display()))
        })?;
        graph.fixed[n] = true;
    }
    let s = scale();
    let mut g2o_information = Vec::with_capacity(edges.len());
    let mut repaired = 0;
    for (line_no, i, j, z, info) in edges {
        let (Some(&a), Some(&b)) = (index.get(&i), index.get(&j)) else {
            return Err(err(
                line_no,
                format!("edge {i} → {j} names a vertex that is neither declared nor reachable"),
            ));
        };
        let info = if info.cholesky().is_some() {
            info
        } else {
            match policy {
                InformationPolicy::Reject => {
                    return Err(err(line_no, format!(
                        "edge {i} → {j}: information matrix is not positive definite (read with InformationPolicy::Repair to fix it)"
                    )))
                }
                InformationPolicy::Repair => {
                    repaired += 1;
                    nearest_positive_definite(&info)
                }
            }
        };
        graph
            .add_edge(Edge {
                from: a,
                to: b,
                measurement: z,
                information: s * info * s,
                kernel: RobustKernel::None,
            })
            .map_err(|e| err(line_no, e.to_string()))?;
        g2o_information.push(info);
    }
    Ok(G2oGraph {
        graph,
        ids,
        g2o_information,
        repaired,
    })
}

/// Reads a g2o file.
pub fn read_g2o(path: impl AsRef<Path>, policy: InformationPolicy) -> Result<G2oGraph> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| pvmap_core::Error::io(path, e))?;
    parse_g2o(&text, path, policy)
}

fn tum(pose: &Se3) -> [f64; 7] {
    pvmap_core::se3::tum_from_pose(pose)
}

impl G2oGraph {
    /// A pose graph as a g2o file would hold it: vertex ids `0..n`, each edge's information
    /// converted back to g2o's `[Δt; q_vec]` coordinates (`S⁻¹ Ω S⁻¹`, the inverse of what
    /// reading does), so a synthetic graph can be written and read by other tools.
    pub fn from_pose_graph(graph: PoseGraph) -> Self {
        let s_inv = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 2.0, 2.0, 2.0));
        let g2o_information = graph
            .edges
            .iter()
            .map(|e| s_inv * e.information * s_inv)
            .collect();
        Self {
            ids: (0..graph.poses.len() as i64).collect(),
            graph,
            g2o_information,
            repaired: 0,
        }
    }

    /// The graph as g2o text (current poses, original measurements and information).
    pub fn to_g2o_string(&self) -> String {
        let mut out = String::new();
        for (id, pose) in self.ids.iter().zip(&self.graph.poses) {
            let v = tum(pose);
            let _ = writeln!(
                out,
                "VERTEX_SE3:QUAT {id} {} {} {} {} {} {} {}",
                v[0], v[1], v[2], v[3], v[4], v[5], v[6]
            );
        }
        for (e, info) in self.graph.edges.iter().zip(&self.g2o_information) {
            let v = tum(&e.measurement);
            let _ = write!(
                out,
                "EDGE_SE3:QUAT {} {} {} {} {} {} {} {} {}",
                self.ids[e.from], self.ids[e.to], v[0], v[1], v[2], v[3], v[4], v[5], v[6]
            );
            for r in 0..6 {
                for c in r..6 {
                    let _ = write!(out, " {}", info[(r, c)]);
                }
            }
            out.push('\n');
        }
        let fixed: Vec<String> = self
            .ids
            .iter()
            .zip(&self.graph.fixed)
            .filter(|(_, f)| **f)
            .map(|(id, _)| id.to_string())
            .collect();
        if !fixed.is_empty() {
            let _ = writeln!(out, "FIX {}", fixed.join(" "));
        }
        out
    }

    /// Writes the graph as a g2o file (atomically).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        pvmap_core::io::write_atomic(path.as_ref(), self.to_g2o_string().as_bytes())?;
        Ok(())
    }

    /// g2o's χ²: `Σ eᵀΩe` with `e = [Δt; q_vec]` of `Z⁻¹ T_i⁻¹ T_j` (quaternion with w ≥ 0).
    pub fn g2o_chi2(&self) -> f64 {
        self.graph
            .edges
            .iter()
            .zip(&self.g2o_information)
            .map(|(e, info)| {
                let error = e.measurement.inverse()
                    * self.graph.poses[e.from].inverse()
                    * self.graph.poses[e.to];
                let q = error.rotation.quaternion();
                let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
                let t = error.translation.vector;
                let v = Vector6::new(t.x, t.y, t.z, sign * q.i, sign * q.j, sign * q.k);
                (v.transpose() * info * v)[0]
            })
            .sum()
    }
}

/// A quaternion-and-translation pose (for tests and tools).
pub fn pose(t: [f64; 3], q_xyzw: [f64; 4]) -> Se3 {
    Se3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(
            q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2],
        )),
    )
}

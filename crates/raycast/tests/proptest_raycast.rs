//! Property tests of the public ray-casting API (issue 16, item 1): random and deliberately
//! degenerate meshes (duplicate vertices, collinear and zero-area faces, one-face meshes, huge
//! and tiny coordinates) and random rays, cameras and poses. Invariants: no panic, errors for
//! bad input, distances within the accepted range, hit points on the hit triangle, the first hit
//! no farther than any hit a brute-force intersector finds, any-hit consistent with first-hit,
//! rendered depth within `[near, far]`, visible indices in range, sorted and unique.

#![allow(clippy::needless_range_loop)]

use proptest::prelude::*;
use raycast::{render, visible, Affine, Camera, Occluder, Target, TriMesh, VisibilityOptions};

const CASES: u32 = 256;

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// Möller–Trumbore on one triangle, unit direction; (t, u, v) without any acceleration.
fn brute(
    o: [f64; 3],
    d: [f64; 3],
    a: [f64; 3],
    b: [f64; 3],
    c: [f64; 3],
) -> Option<(f64, f64, f64)> {
    let e1 = sub(b, a);
    let e2 = sub(c, a);
    let p = cross(d, e2);
    let det = dot(e1, p);
    if det.abs() < 1e-300 {
        return None;
    }
    let s = sub(o, a);
    let u = dot(s, p) / det;
    let q = cross(s, e1);
    let v = dot(d, q) / det;
    let t = dot(e2, q) / det;
    (u >= 0.0 && v >= 0.0 && u + v <= 1.0 && t >= 0.0).then_some((t, u, v))
}

/// Vertices on a lattice scaled by `scale` (duplicates and collinear triples are common), faces
/// as random index triples (repeated indices give zero-area faces on purpose).
fn mesh_strategy() -> impl Strategy<Value = (Vec<f64>, Vec<i64>, f64)> {
    (
        prop_oneof![Just(1e-6), Just(1e-3), Just(1.0), Just(1e3), Just(1e6)],
        prop::collection::vec(prop::array::uniform3(-4i32..=4), 3..24),
    )
        .prop_flat_map(|(scale, lattice)| {
            let nv = lattice.len() as i64;
            let verts: Vec<f64> = lattice
                .iter()
                .flat_map(|p| p.map(|c| c as f64 * scale * 0.25))
                .collect();
            (
                Just(verts),
                prop::collection::vec(prop::array::uniform3(0..nv), 1..20)
                    .prop_map(|f| f.into_iter().flatten().collect::<Vec<i64>>()),
                Just(scale),
            )
        })
}

fn rays_strategy(n: usize) -> impl Strategy<Value = Vec<([f64; 3], [f64; 3])>> {
    prop::collection::vec(
        (
            prop::array::uniform3(-3.0f64..3.0),
            prop::array::uniform3(-1.0f64..1.0).prop_filter("non-zero", |d| norm(*d) > 1e-3),
        ),
        1..n,
    )
}

fn rotation(axis: [f64; 3], angle: f64) -> [[f64; 3]; 3] {
    let n = norm(axis).max(1e-12);
    let [x, y, z] = axis.map(|a| a / n);
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

/// A rigid `camera_from_object` with the object `dist` in front of the camera.
fn pose_strategy() -> impl Strategy<Value = Affine> {
    (
        prop::array::uniform3(-1.0f64..1.0),
        -3.2f64..3.2,
        prop::array::uniform2(-0.3f64..0.3),
        0.2f64..3.0,
    )
        .prop_map(|(axis, angle, xy, dist)| {
            let r = rotation(axis, angle);
            let mut a = [0.0; 16];
            for i in 0..3 {
                for j in 0..3 {
                    a[i * 4 + j] = r[i][j];
                }
            }
            a[3] = xy[0];
            a[7] = xy[1];
            a[11] = dist;
            a[15] = 1.0;
            Affine::from_matrix4(&a, "pose").expect("rigid")
        })
}

/// Fixed seed under CI (a failure there reproduces from the seed); random locally, so local
/// runs keep exploring. `PROPTEST_RNG_SEED` still overrides both.
fn config() -> ProptestConfig {
    let mut cfg = ProptestConfig::with_cases(CASES);
    if std::env::var_os("CI").is_some() && std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        cfg.rng_seed = proptest::test_runner::RngSeed::Fixed(0x9e37_79b9_7f4a_7c15);
    }
    cfg.failure_persistence = None;
    cfg
}

proptest! {
    #![proptest_config(config())]

    /// Building never panics: either a mesh or an error naming `vertices`/`faces`.
    #[test]
    fn mesh_new_is_total(v in prop::collection::vec(prop_oneof![
            -1e3f64..1e3, Just(f64::NAN), Just(f64::INFINITY), Just(0.0)], 0..30),
        f in prop::collection::vec(-2i64..12, 0..30)) {
        match TriMesh::new(&v, &f) {
            Ok(m) => {
                prop_assert!(m.n_degenerate() < m.faces().len());
                prop_assert!(m.faces().iter().flatten().all(|&k| (k as usize) < m.vertices().len()));
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains("vertices") || msg.contains("faces"), "{}", msg);
            }
        }
    }

    /// First hits: distance in range, face in range, point on the face (barycentric), no
    /// brute-force hit nearer, a clear brute-force hit never missed, any-hit == first-hit.
    #[test]
    fn cast_matches_brute_force((v, f, scale) in mesh_strategy(), rays in rays_strategy(40),
                                min_d in prop_oneof![Just(0.0), 0.0f64..0.5]) {
        let Ok(mesh) = TriMesh::new(&v, &f) else { return Ok(()); };
        let s = scale.max(1.0);  // ray origins span +-3 x scale
        let o: Vec<f64> = rays.iter().flat_map(|(o, _)| o.map(|c| c * scale)).collect();
        let d: Vec<f64> = rays.iter().flat_map(|(_, d)| *d).collect();
        let min_d = min_d * scale;
        let hits = mesh.cast_batch(&o, &d, min_d, f64::INFINITY).unwrap();
        let any = mesh.occluded_batch(&o, &d, min_d, f64::INFINITY).unwrap();
        let verts = mesh.vertices();
        for r in 0..rays.len() {
            let orig = [o[3 * r], o[3 * r + 1], o[3 * r + 2]];
            let n = norm(rays[r].1);
            let dir = rays[r].1.map(|c| c / n);
            let tol = 1e-9 * s;
            let mut best = f64::INFINITY;
            let mut clear = false;
            for (k, tri) in mesh.faces().iter().enumerate() {
                let [a, b, c] = tri.map(|i| verts[i as usize]);
                let area = norm(cross(sub(b, a), sub(c, a)));
                let longest = norm(sub(b, a)).max(norm(sub(c, a))).max(norm(sub(c, b)));
                if area.is_nan() || area <= 1e-9 * longest * longest {
                    continue; // degenerate: never hit by contract
                }
                if let Some((t, u, w)) = brute(orig, dir, a, b, c) {
                    if t >= min_d {
                        best = best.min(t);
                        // well inside the face and the range: robust to rounding
                        if u > 1e-6 && w > 1e-6 && u + w < 1.0 - 1e-6 && t > min_d + 1e-6 * s {
                            clear = true;
                        }
                    }
                }
                let _ = k;
            }
            prop_assert_eq!(any[r], hits.face[r] >= 0, "ray {}", r);
            if hits.face[r] < 0 {
                prop_assert!(hits.distance[r] == f64::INFINITY);
                prop_assert!(!clear, "ray {} misses a triangle it crosses well inside", r);
                continue;
            }
            let t = hits.distance[r];
            prop_assert!(t.is_finite() && t >= min_d, "distance {} < min {}", t, min_d);
            prop_assert!(t <= best + tol * 10.0 + 1e-7 * t, "first hit {} beyond brute {}", t, best);
            let face = hits.face[r] as usize;
            prop_assert!(face < mesh.faces().len());
            let [a, b, c] = mesh.faces()[face].map(|i| verts[i as usize]);
            let [u, w] = hits.barycentric[r];
            prop_assert!(u >= -1e-9 && w >= -1e-9 && u + w <= 1.0 + 1e-9, "bary {} {}", u, w);
            let p = hits.point[r];
            let on = [0, 1, 2].map(|i| (1.0 - u - w) * a[i] + u * b[i] + w * c[i]);
            let err = norm(sub(p, on));
            prop_assert!(err <= 1e-7 * (s + t), "hit point {:?} off the face by {}", p, err);
            prop_assert!((norm(hits.normal[r]) - 1.0).abs() < 1e-9);
        }
    }

    /// Rendering: depth in [near, far] or inf, indices in range; the footprint never changes
    /// the picture.
    #[test]
    fn render_is_within_range((v, f, _) in mesh_strategy(), pose in pose_strategy(),
                              stride in 1usize..6, near in 0.0f64..0.5, span in 0.1f64..5.0) {
        let Ok(mesh) = TriMesh::new(&v.iter().map(|x| x / 1.0).collect::<Vec<_>>(), &f) else {
            return Ok(());
        };
        let cam = Camera::pinhole(60.0, 60.0, 32.0, 24.0, 64, 48, stride, near, near + span)
            .unwrap();
        let img = render(&cam, &[(&mesh, pose)], true);
        let full = render(&cam, &[(&mesh, pose)], false);
        prop_assert_eq!(&img, &full);
        prop_assert_eq!(img.depth.len(), cam.rows() * cam.cols());
        for k in 0..img.depth.len() {
            if img.face[k] < 0 {
                prop_assert!(img.depth[k] == f64::INFINITY && img.mesh[k] == -1);
            } else {
                let z = img.depth[k];
                prop_assert!(z >= near - 1e-12 && z <= near + span + 1e-9, "z {}", z);
                prop_assert!(img.range[k] >= z - 1e-12, "range {} < depth {}", img.range[k], z);
                prop_assert!((img.face[k] as usize) < mesh.faces().len() && img.mesh[k] == 0);
            }
        }
    }

    /// Visibility: indices in range, sorted and unique; a trajectory's union is the union of
    /// its waypoints; an occluder only removes what is seen.
    #[test]
    fn visible_indices_are_valid((v, f, _) in mesh_strategy(),
                                 poses in prop::collection::vec(pose_strategy(), 2..7),
                                 stride in 2usize..6) {
        let Ok(mesh) = TriMesh::new(&v, &f) else { return Ok(()); };
        let cam = Camera::pinhole(60.0, 60.0, 32.0, 24.0, 64, 48, stride, 0.05, 10.0).unwrap();
        let n_t = if poses.len() % 2 == 0 { 2 } else { 1 };
        let opts = VisibilityOptions::default();
        let vis = visible(&mesh, &cam, &poses, n_t, &[], Target::FaceVertex, opts).unwrap();
        let occ = [Occluder { mesh: &mesh, camera_from_occluder: &poses }];
        let hidden = visible(&mesh, &cam, &poses, n_t, &occ, Target::FaceVertex, opts).unwrap();
        let nv = mesh.vertices().len() as u32;
        let n_m = poses.len() / n_t;
        for t in 0..n_t {
            let mut union: Vec<u32> = Vec::new();
            for m in 0..n_m {
                let w = vis.waypoint(t, m);
                prop_assert!(w.indices.windows(2).all(|p| p[0] < p[1]));
                prop_assert!(w.indices.iter().all(|&i| i < nv));
                prop_assert!(w.faces.iter().all(|&i| (i as usize) < mesh.faces().len()));
                prop_assert!(w.hits <= w.rays && w.points.len() == w.hits - w.occluded);
                let h = hidden.waypoint(t, m);
                prop_assert!(h.indices.iter().all(|i| w.indices.binary_search(i).is_ok()));
                union.extend(&w.indices);
            }
            union.sort_unstable();
            union.dedup();
            prop_assert_eq!(&vis.unions[t], &union);
        }
    }

    /// Bad poses and counts are errors, never panics.
    #[test]
    fn bad_poses_are_errors(a in prop::array::uniform16(prop_oneof![
            -2.0f64..2.0, Just(0.0), Just(f64::NAN), Just(1.0)])) {
        match Affine::from_matrix4(&a, "pose") {
            Ok(p) => {
                let (v, f) = (vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0], vec![0, 1, 2]);
                let mesh = TriMesh::new(&v, &f).unwrap();
                let cam = Camera::pinhole(10.0, 10.0, 4.0, 4.0, 8, 8, 1, 0.0, 5.0).unwrap();
                let _ = render(&cam, &[(&mesh, p)], true);
                prop_assert!(visible(&mesh, &cam, &[p, p, p], 2, &[], Target::FaceVertex,
                                     VisibilityOptions::default()).is_err());
            }
            Err(e) => prop_assert!(e.to_string().contains("pose")),
        }
    }
}

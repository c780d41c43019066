//! Integration tests of the public API against independent references: a brute-force
//! plane-then-inside-test intersector, analytic boxes and spheres, and set identities.

#![allow(clippy::needless_range_loop)]

use raycast::{
    render, visible, Affine, Camera, FaceCandidates, KdTree, Occluder, Target, TriMesh,
    VisibilityOptions,
};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
}

/// Axis-aligned box centred at the origin, 12 outward-wound triangles.
fn box_mesh(h: [f64; 3]) -> (Vec<f64>, Vec<i64>) {
    let mut v = Vec::new();
    for i in 0..8 {
        for k in 0..3 {
            v.push(if (i >> k) & 1 == 1 { h[k] } else { -h[k] });
        }
    }
    let f = vec![
        0, 2, 1, 1, 2, 3, // z-
        4, 5, 6, 5, 7, 6, // z+
        0, 1, 4, 1, 5, 4, // y-
        2, 6, 3, 3, 6, 7, // y+
        0, 4, 2, 2, 4, 6, // x-
        1, 3, 5, 3, 7, 5, // x+
    ];
    (v, f)
}

/// UV sphere of radius r.
fn sphere_mesh(r: f64, n_lat: usize, n_lon: usize) -> (Vec<f64>, Vec<i64>) {
    let mut v = vec![0.0, 0.0, r];
    for i in 1..n_lat {
        let th = std::f64::consts::PI * i as f64 / n_lat as f64;
        for j in 0..n_lon {
            let ph = 2.0 * std::f64::consts::PI * j as f64 / n_lon as f64;
            v.extend_from_slice(&[
                r * th.sin() * ph.cos(),
                r * th.sin() * ph.sin(),
                r * th.cos(),
            ]);
        }
    }
    v.extend_from_slice(&[0.0, 0.0, -r]);
    let ring = |i: usize, j: usize| (1 + (i - 1) * n_lon + j % n_lon) as i64;
    let south = (1 + (n_lat - 1) * n_lon) as i64;
    let mut f = Vec::new();
    for j in 0..n_lon {
        f.extend_from_slice(&[0, ring(1, j), ring(1, j + 1)]);
        f.extend_from_slice(&[south, ring(n_lat - 1, j + 1), ring(n_lat - 1, j)]);
    }
    for i in 1..n_lat - 1 {
        for j in 0..n_lon {
            f.extend_from_slice(&[ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)]);
            f.extend_from_slice(&[ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]);
        }
    }
    (v, f)
}

/// Independent reference: plane intersection, then an inside test by signed sub-areas.
fn brute(v: &[f64], f: &[i64], o: [f64; 3], d: [f64; 3]) -> Option<(f64, usize)> {
    let p = |i: i64| {
        [
            v[3 * i as usize],
            v[3 * i as usize + 1],
            v[3 * i as usize + 2],
        ]
    };
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let cr = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let dt = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut best: Option<(f64, usize)> = None;
    for (fi, t) in f.chunks_exact(3).enumerate() {
        let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
        let n = cr(sub(b, a), sub(c, a));
        let den = dt(n, d);
        if den.abs() < 1e-15 {
            continue;
        }
        let s = dt(n, sub(a, o)) / den;
        if s < 0.0 {
            continue;
        }
        let x = [o[0] + s * d[0], o[1] + s * d[1], o[2] + s * d[2]];
        let inside = [(a, b), (b, c), (c, a)]
            .iter()
            .all(|&(e0, e1)| dt(cr(sub(e1, e0), sub(x, e0)), n) >= -1e-14);
        if inside && best.is_none_or(|(bs, _)| s < bs) {
            best = Some((s, fi));
        }
    }
    best
}

fn unit(d: [f64; 3]) -> [f64; 3] {
    let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    [d[0] / l, d[1] / l, d[2] / l]
}

fn pose(r: [[f64; 3]; 3], p: [f64; 3]) -> Affine {
    let mut m = [0.0; 16];
    for i in 0..3 {
        for j in 0..3 {
            m[4 * i + j] = r[i][j];
        }
        m[4 * i + 3] = p[i];
    }
    m[15] = 1.0;
    Affine::from_matrix4(&m, "pose").unwrap()
}

fn rot_y(a: f64) -> [[f64; 3]; 3] {
    [
        [a.cos(), 0.0, a.sin()],
        [0.0, 1.0, 0.0],
        [-a.sin(), 0.0, a.cos()],
    ]
}

#[test]
fn bvh_agrees_with_brute_force_on_sphere() {
    let (v, f) = sphere_mesh(0.3, 24, 48);
    let mesh = TriMesh::new(&v, &f).unwrap();
    let mut rng = Rng(7);
    let (mut os, mut ds) = (Vec::new(), Vec::new());
    for _ in 0..3000 {
        let o = [
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        ];
        let target = [
            rng.range(-0.35, 0.35),
            rng.range(-0.35, 0.35),
            rng.range(-0.35, 0.35),
        ];
        os.extend_from_slice(&o);
        ds.extend_from_slice(&unit([
            target[0] - o[0],
            target[1] - o[1],
            target[2] - o[2],
        ]));
    }
    let hits = mesh.cast_batch(&os, &ds, 0.0, f64::INFINITY).unwrap();
    let mut agree = 0;
    for r in 0..3000 {
        let o = [os[3 * r], os[3 * r + 1], os[3 * r + 2]];
        let d = [ds[3 * r], ds[3 * r + 1], ds[3 * r + 2]];
        match (brute(&v, &f, o, d), hits.face[r]) {
            (Some((t, _)), fc) if fc >= 0 => {
                assert!(
                    (t - hits.distance[r]).abs() < 1e-12,
                    "ray {r}: {t} vs {}",
                    hits.distance[r]
                );
                agree += 1;
            }
            (None, -1) => agree += 1,
            _ => {}
        }
    }
    assert!(agree >= 2997, "agreement {agree}/3000");
}

#[test]
fn box_analytic_outside_inside_grazing_parallel() {
    let (v, f) = box_mesh([0.1, 0.2, 0.3]);
    let mesh = TriMesh::new(&v, &f).unwrap();
    // From outside along -z onto the top face at z = 0.3.
    let h = mesh
        .cast([0.03, -0.07, 1.0], [0.0, 0.0, -1.0], 0.0, f64::INFINITY)
        .unwrap();
    assert!((h.t - 0.7).abs() < 1e-15);
    assert!((mesh.normals()[h.face as usize][2] - 1.0).abs() < 1e-15);
    // From inside: the first wall along +x is at x = 0.1.
    let h = mesh
        .cast([0.02, 0.0, 0.0], [1.0, 0.0, 0.0], 0.0, f64::INFINITY)
        .unwrap();
    assert!((h.t - 0.08).abs() < 1e-15);
    // Grazing past the x = 0.1 wall: just outside misses, just inside hits the far face.
    assert!(mesh
        .cast([0.1 + 1e-9, 0.0, 1.0], [0.0, 0.0, -1.0], 0.0, f64::INFINITY)
        .is_none());
    let h = mesh
        .cast([0.1 - 1e-9, 0.0, 1.0], [0.0, 0.0, -1.0], 0.0, f64::INFINITY)
        .unwrap();
    assert!((h.t - 0.7).abs() < 1e-15);
    // Parallel to a face, outside the slab: miss; inside the slab: the side wall.
    assert!(mesh
        .cast([-1.0, 0.0, 0.3 + 1e-6], [1.0, 0.0, 0.0], 0.0, f64::INFINITY)
        .is_none());
    let h = mesh
        .cast([-1.0, 0.0, 0.3 - 1e-6], [1.0, 0.0, 0.0], 0.0, f64::INFINITY)
        .unwrap();
    assert!((h.t - 0.9).abs() < 1e-15);
    // max_distance is inclusive and respected.
    assert!(mesh
        .cast([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], 0.0, 0.7)
        .is_some());
    assert!(mesh
        .cast([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], 0.0, 0.69)
        .is_none());
    assert!(mesh.occluded([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], 0.0, 0.7));
    assert!(!mesh.occluded([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], 0.0, 0.69));
}

#[test]
fn degenerate_triangles_are_skipped_and_bad_input_named() {
    let (mut v, mut f) = box_mesh([0.1, 0.1, 0.1]);
    // A zero-area sliver in front of the box.
    v.extend_from_slice(&[-1.0, 0.0, 0.5, 1.0, 0.0, 0.5, 0.0, 0.0, 0.5]);
    f.extend_from_slice(&[8, 9, 10, 8, 8, 9]);
    let mesh = TriMesh::new(&v, &f).unwrap();
    assert_eq!(mesh.n_degenerate(), 2);
    let h = mesh
        .cast([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], 0.0, f64::INFINITY)
        .unwrap();
    assert!((h.t - 0.9).abs() < 1e-15);
    let msg = |e: raycast::RaycastError| e.to_string();
    assert!(msg(TriMesh::new(&[], &[0, 1, 2]).unwrap_err()).contains("`vertices`"));
    assert!(msg(TriMesh::new(&v, &[]).unwrap_err()).contains("`faces`"));
    assert!(msg(TriMesh::new(&v, &[0, 1, 99]).unwrap_err()).contains("`faces`"));
    assert!(msg(TriMesh::new(&v, &[0, 1, -1]).unwrap_err()).contains("`faces`"));
    assert!(msg(TriMesh::new(&v, &[8, 9, 10]).unwrap_err()).contains("degenerate"));
    assert!(
        msg(mesh.cast_batch(&[0.0; 3], &[0.0; 3], 0.0, 1.0).unwrap_err()).contains("`directions`")
    );
    assert!(msg(mesh
        .cast_batch(&[0.0; 3], &[f64::NAN, 0.0, 1.0], 0.0, 1.0)
        .unwrap_err())
    .contains("`directions`"));
    assert!(msg(mesh
        .cast_batch(&[f64::NAN, 0.0, 0.0], &[0.0, 0.0, 1.0], 0.0, 1.0)
        .unwrap_err())
    .contains("`origins`"));
    assert!(msg(mesh
        .cast_batch(&[0.0; 6], &[0.0, 0.0, 1.0], 0.0, 1.0)
        .unwrap_err())
    .contains("`directions`"));
    assert!(msg(mesh
        .cast_batch(&[0.0; 3], &[0.0, 0.0, 1.0], 0.0, f64::NAN)
        .unwrap_err())
    .contains("`max_distance`"));
}

#[test]
fn render_equals_per_pixel_casts_and_depth_is_z() {
    let (v, f) = sphere_mesh(0.1, 16, 32);
    let mesh = TriMesh::new(&v, &f).unwrap();
    let (bv, bf) = box_mesh([0.05, 0.05, 0.05]);
    let cube = TriMesh::new(&bv, &bf).unwrap();
    let cam = Camera::pinhole(120.0, 110.0, 40.0, 30.0, 80, 60, 1, 0.05, 5.0).unwrap();
    let p_sphere = pose(rot_y(0.3), [0.02, -0.01, 0.8]);
    let p_cube = pose(rot_y(-0.5), [0.08, 0.03, 0.6]);
    for use_fp in [true, false] {
        let img = render(&cam, &[(&mesh, p_sphere), (&cube, p_cube)], use_fp);
        let mut n_hit = [0, 0];
        for k in 0..cam.rows() * cam.cols() {
            let d = cam.directions()[k];
            let (tmin, tmax) = cam.t_range(k);
            let mut best = (f64::INFINITY, -1i64, -1i64);
            for (mi, (m, p)) in [(&mesh, p_sphere), (&cube, p_cube)].iter().enumerate() {
                let inv = p.inverse();
                if let Some(h) = m.cast(inv.translation(), inv.vector(d), tmin, tmax) {
                    if h.t < best.0 {
                        best = (h.t, h.face as i64, mi as i64);
                    }
                }
            }
            assert_eq!((img.face[k], img.mesh[k]), (best.1, best.2), "pixel {k}");
            if best.2 >= 0 {
                n_hit[best.2 as usize] += 1;
                assert_eq!(img.range[k], best.0);
                assert!((img.depth[k] - best.0 * d[2]).abs() < 1e-15);
            } else {
                assert!(img.depth[k].is_infinite());
            }
        }
        assert!(n_hit[0] > 100 && n_hit[1] > 100, "{n_hit:?}");
    }
}

fn trajectory_poses(n_traj: usize, n_wp: usize) -> Vec<Affine> {
    let mut out = Vec::new();
    for t in 0..n_traj {
        for m in 0..n_wp {
            let a = 0.4 * t as f64 + 0.25 * m as f64;
            out.push(pose(
                rot_y(a),
                [0.01 * m as f64, 0.0, 0.7 + 0.02 * t as f64],
            ));
        }
    }
    out
}

#[test]
fn visibility_union_footprint_and_occluder() {
    let (v, f) = sphere_mesh(0.1, 20, 40);
    let mesh = TriMesh::new(&v, &f).unwrap();
    let cam = Camera::pinhole(150.0, 150.0, 50.0, 40.0, 100, 80, 2, 0.1, 3.0).unwrap();
    let poses = trajectory_poses(3, 4);
    let opts = VisibilityOptions::default();
    let vis = visible(&mesh, &cam, &poses, 3, &[], Target::FaceVertex, opts).unwrap();
    let all = visible(
        &mesh,
        &cam,
        &poses,
        3,
        &[],
        Target::FaceVertex,
        VisibilityOptions {
            footprint: false,
            ..opts
        },
    )
    .unwrap();
    assert_eq!(
        vis.waypoints
            .iter()
            .map(|w| (&w.faces, &w.indices, &w.points))
            .collect::<Vec<_>>(),
        all.waypoints
            .iter()
            .map(|w| (&w.faces, &w.indices, &w.points))
            .collect::<Vec<_>>()
    );
    assert!(
        vis.waypoints.iter().map(|w| w.rays).sum::<usize>()
            < all.waypoints.iter().map(|w| w.rays).sum::<usize>()
    );
    for t in 0..3 {
        let mut u: Vec<u32> = (0..4)
            .flat_map(|m| vis.waypoint(t, m).indices.clone())
            .collect();
        u.sort_unstable();
        u.dedup();
        assert_eq!(u, vis.unions[t]);
        assert!(vis.unions[t].len() > vis.waypoint(t, 0).indices.len());
    }
    // Per-waypoint faces equal the face image of a render.
    let img = render(&cam, &[(&mesh, poses[5])], false);
    let mut faces: Vec<u32> = img
        .face
        .iter()
        .filter(|&&f| f >= 0)
        .map(|&f| f as u32)
        .collect();
    faces.sort_unstable();
    faces.dedup();
    assert_eq!(faces, vis.waypoints[5].faces);

    // A plate between camera and sphere hides exactly the rays a render says it covers.
    let (pv, pf) = box_mesh([0.03, 0.03, 0.002]);
    let plate = TriMesh::new(&pv, &pf).unwrap();
    let occ_poses: Vec<Affine> = poses
        .iter()
        .map(|_| pose(rot_y(0.0), [0.0, 0.0, 0.45]))
        .collect();
    let occ = [Occluder {
        mesh: &plate,
        camera_from_occluder: &occ_poses,
    }];
    let hid = visible(&mesh, &cam, &poses, 3, &occ, Target::FaceVertex, opts).unwrap();
    for w in 0..poses.len() {
        let img = render(&cam, &[(&mesh, poses[w]), (&plate, occ_poses[w])], false);
        let mut faces: Vec<u32> = img
            .face
            .iter()
            .zip(&img.mesh)
            .filter(|(_, &m)| m == 0)
            .map(|(&f, _)| f as u32)
            .collect();
        faces.sort_unstable();
        faces.dedup();
        assert_eq!(faces, hid.waypoints[w].faces, "waypoint {w}");
        let covered = img.mesh.iter().filter(|&&m| m == 1).count();
        assert!(hid.waypoints[w].occluded > 0 && hid.waypoints[w].occluded <= covered);
        assert_eq!(
            hid.waypoints[w].hits - hid.waypoints[w].occluded,
            hid.waypoints[w].points.len()
        );
    }
    // Nearest-point targets: indices into a given set.
    let kd = KdTree::new(&v).unwrap();
    let vis_pts = visible(&mesh, &cam, &poses, 3, &[], Target::NearestPoint(&kd), opts).unwrap();
    for (a, b) in vis_pts.waypoints.iter().zip(&vis.waypoints) {
        assert_eq!(a.points, b.points);
        assert!(!a.indices.is_empty());
    }
    // Bad shapes are named.
    let e = visible(&mesh, &cam, &poses, 5, &[], Target::FaceVertex, opts).unwrap_err();
    assert!(e.to_string().contains("`camera_from_object`"));
    let short = [Occluder {
        mesh: &plate,
        camera_from_occluder: &occ_poses[..3],
    }];
    let e = visible(&mesh, &cam, &poses, 3, &short, Target::FaceVertex, opts).unwrap_err();
    assert!(e.to_string().contains("`occluders`"));
}

#[test]
fn angular_grid_footprint_is_exact() {
    let (v, f) = sphere_mesh(0.1, 12, 24);
    let mesh = TriMesh::new(&v, &f).unwrap();
    let step = 0.7f64.to_radians();
    let ang: Vec<f64> = (0..76)
        .map(|k| (-26.5f64).to_radians() + k as f64 * step)
        .collect();
    let cam = Camera::angular(ang.clone(), ang, 0.1, 3.0).unwrap();
    assert_eq!(cam.rows() * cam.cols(), 5776);
    let poses = trajectory_poses(2, 3);
    let a = visible(
        &mesh,
        &cam,
        &poses,
        2,
        &[],
        Target::FaceVertex,
        VisibilityOptions::default(),
    )
    .unwrap();
    let b = visible(
        &mesh,
        &cam,
        &poses,
        2,
        &[],
        Target::FaceVertex,
        VisibilityOptions {
            footprint: false,
            keep_points: true,
            face_vertices: false,
        },
    )
    .unwrap();
    assert_eq!(a.unions, b.unions);
    assert!(a.unions.iter().all(|u| !u.is_empty()));
}

#[test]
fn face_candidates_give_the_kd_trees_nearest_point() {
    // 20 random points on every face of a sphere mesh (ray hits lie on faces, the only queries
    // the per-face lists answer), against 97 points scattered on and off the surface plus, for
    // exact ties, 10 duplicates of them
    let (v, f) = sphere_mesh(0.1, 12, 24);
    let mesh = TriMesh::new(&v, &f).unwrap();
    let mut rng = Rng(7);
    let mut pts: Vec<f64> = (0..97 * 3).map(|_| rng.range(-0.12, 0.12)).collect();
    pts.extend_from_within(..30); // 10 exact duplicates: ties go to the lower index
    let (kd, fc) = (
        KdTree::new(&pts).unwrap(),
        FaceCandidates::new(&mesh, &pts).unwrap(),
    );
    assert!(fc.mean_shortlist() < 20.0, "{}", fc.mean_shortlist());
    let verts = mesh.vertices();
    for (fi, face) in mesh.faces().iter().enumerate() {
        let [a, b, c] = face.map(|k| verts[k as usize]);
        for _ in 0..20 {
            let (mut u, mut w) = (rng.next(), rng.next());
            if u + w > 1.0 {
                (u, w) = (1.0 - u, 1.0 - w);
            }
            let p: [f64; 3] = std::array::from_fn(|k| a[k] + u * (b[k] - a[k]) + w * (c[k] - a[k]));
            assert_eq!(fc.nearest(fi as u32, p), kd.nearest(p), "face {fi}");
        }
    }
    // the visibility with either target is the same, and a list for another mesh is refused
    let cam = Camera::pinhole(150.0, 150.0, 50.0, 40.0, 100, 80, 2, 0.1, 3.0).unwrap();
    let poses = trajectory_poses(3, 4);
    let opts = VisibilityOptions::default();
    let a = visible(&mesh, &cam, &poses, 3, &[], Target::NearestPoint(&kd), opts).unwrap();
    let b = visible(
        &mesh,
        &cam,
        &poses,
        3,
        &[],
        Target::FaceCandidates(&fc),
        opts,
    )
    .unwrap();
    assert_eq!(a, b);
    let (bv, bf) = box_mesh([0.1, 0.1, 0.1]);
    let other = FaceCandidates::new(&TriMesh::new(&bv, &bf).unwrap(), &pts).unwrap();
    let e = visible(
        &mesh,
        &cam,
        &poses,
        3,
        &[],
        Target::FaceCandidates(&other),
        opts,
    );
    assert!(e.unwrap_err().to_string().contains("`points`"));
    for bad in [vec![], vec![0.0; 4], vec![0.0, f64::NAN, 0.0]] {
        let e = FaceCandidates::new(&mesh, &bad).unwrap_err();
        assert!(e.to_string().contains("`points`"));
    }
}

#[test]
fn face_vertices_in_the_same_pass_equal_a_separate_face_vertex_call() {
    let (v, f) = sphere_mesh(0.1, 20, 40);
    let mesh = TriMesh::new(&v, &f).unwrap();
    let (pv, pf) = box_mesh([0.03, 0.03, 0.002]);
    let plate = TriMesh::new(&pv, &pf).unwrap();
    let cam = Camera::pinhole(150.0, 150.0, 50.0, 40.0, 100, 80, 2, 0.1, 3.0).unwrap();
    let poses = trajectory_poses(3, 4);
    let occ_poses: Vec<Affine> = (0..12)
        .map(|_| pose(rot_y(0.0), [0.01, 0.0, 0.6]))
        .collect();
    let occ = [Occluder {
        mesh: &plate,
        camera_from_occluder: &occ_poses,
    }];
    let mut rng = Rng(3);
    let pts: Vec<f64> = (0..64 * 3).map(|_| rng.range(-0.1, 0.1)).collect();
    let fc = FaceCandidates::new(&mesh, &pts).unwrap();
    let opts = VisibilityOptions {
        keep_points: false,
        ..Default::default()
    };
    let both = VisibilityOptions {
        face_vertices: true,
        ..opts
    };
    let fused = visible(
        &mesh,
        &cam,
        &poses,
        3,
        &occ,
        Target::FaceCandidates(&fc),
        both,
    )
    .unwrap();
    let pts_only = visible(
        &mesh,
        &cam,
        &poses,
        3,
        &occ,
        Target::FaceCandidates(&fc),
        opts,
    )
    .unwrap();
    let verts = visible(&mesh, &cam, &poses, 3, &occ, Target::FaceVertex, opts).unwrap();
    assert_eq!(fused.unions, pts_only.unions);
    assert_eq!(fused.vertex_unions, verts.unions);
    assert!(pts_only.vertex_unions.iter().all(|u| u.is_empty()));
    for (w, (a, b)) in fused.waypoints.iter().zip(&verts.waypoints).enumerate() {
        assert_eq!(a.vertices, b.indices, "waypoint {w}");
        assert_eq!(
            (a.faces.clone(), a.hits, a.occluded),
            (b.faces.clone(), b.hits, b.occluded)
        );
    }
    assert!(fused.vertex_unions.iter().any(|u| !u.is_empty()));
    assert!(fused.waypoints.iter().any(|w| w.occluded > 0));
}

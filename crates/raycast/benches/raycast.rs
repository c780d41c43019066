//! Criterion benches: our BVH against parry3d-f64's `TriMesh` (the design card's first choice)
//! on one camera beam, plus render and trajectory visibility throughput.
//!
//! Run: `cargo bench -p raycast` (RAYON_NUM_THREADS=2 on the 2-core machines).

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use parry3d_f64::na::{Point3, Vector3};
use parry3d_f64::query::{Ray, RayCast};
use raycast::{
    render, visible, Affine, Camera, FaceCandidates, KdTree, Occluder, Target, TriMesh,
    VisibilityOptions,
};

/// UV sphere of radius `r` with `2 * n_lon * (n_lat - 1)` faces.
fn sphere(r: f64, n_lat: usize, n_lon: usize) -> (Vec<f64>, Vec<i64>) {
    let mut v = vec![0.0, 0.0, r];
    for i in 1..n_lat {
        let th = std::f64::consts::PI * i as f64 / n_lat as f64;
        for j in 0..n_lon {
            let ph = 2.0 * std::f64::consts::PI * j as f64 / n_lon as f64;
            // A lumpy sphere, so the BVH sees uneven geometry.
            let rr = r * (1.0 + 0.1 * (3.0 * ph).sin() * (2.0 * th).sin());
            v.extend_from_slice(&[
                rr * th.sin() * ph.cos(),
                0.7 * rr * th.sin() * ph.sin(),
                rr * th.cos(),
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

fn pose(a: f64, p: [f64; 3]) -> Affine {
    let (c, s) = (a.cos(), a.sin());
    Affine::from_matrix4(
        &[
            c, 0.0, s, p[0], 0.0, 1.0, 0.0, p[1], -s, 0.0, c, p[2], 0.0, 0.0, 0.0, 1.0,
        ],
        "pose",
    )
    .unwrap()
}

fn benches(c: &mut Criterion) {
    let (v, f) = sphere(0.1, 65, 128); // 16,384 faces
    let mesh = TriMesh::new(&v, &f).unwrap();
    let pts: Vec<Point3<f64>> = v
        .chunks_exact(3)
        .map(|c| Point3::new(c[0], c[1], c[2]))
        .collect();
    let idx: Vec<[u32; 3]> = f
        .chunks_exact(3)
        .map(|c| [c[0] as u32, c[1] as u32, c[2] as u32])
        .collect();
    let parry = parry3d_f64::shape::TriMesh::new(pts, idx).unwrap();

    let cam = Camera::pinhole(290.0, 290.0, 160.0, 120.0, 320, 240, 1, 0.1, 5.0).unwrap();
    let camera_from_object = pose(0.3, [0.0, 0.0, 0.5]);
    let inv = camera_from_object.inverse();
    let o = inv.translation();
    let dirs: Vec<[f64; 3]> = cam.directions().iter().map(|&d| inv.vector(d)).collect();
    let n_hit = dirs
        .iter()
        .filter(|d| mesh.cast(o, **d, 0.0, f64::INFINITY).is_some())
        .count();
    eprintln!("beam: {} rays, {} hit the 16k-face mesh", dirs.len(), n_hit);

    let mut g = c.benchmark_group("first_hit_320x240_serial");
    g.sample_size(10)
        .throughput(Throughput::Elements(dirs.len() as u64));
    g.bench_function("ours", |b| {
        b.iter(|| {
            dirs.iter()
                .filter(|d| mesh.cast(o, **d, 0.0, f64::INFINITY).is_some())
                .count()
        })
    });
    g.bench_function("parry3d-f64 TriMesh", |b| {
        let po = Point3::new(o[0], o[1], o[2]);
        b.iter(|| {
            dirs.iter()
                .filter(|d| {
                    parry
                        .cast_local_ray(
                            &Ray::new(po, Vector3::new(d[0], d[1], d[2])),
                            f64::MAX,
                            true,
                        )
                        .is_some()
                })
                .count()
        })
    });
    g.finish();

    let mut g = c.benchmark_group("render_320x240");
    g.sample_size(10)
        .throughput(Throughput::Elements(dirs.len() as u64));
    g.bench_function("footprint", |b| {
        b.iter(|| black_box(render(&cam, &[(&mesh, camera_from_object)], true)))
    });
    g.bench_function("all rays", |b| {
        b.iter(|| black_box(render(&cam, &[(&mesh, camera_from_object)], false)))
    });
    g.finish();

    // Planner-like: 50 x 10 waypoints, stride 2, a plate occluder moving with the object.
    let cam2 = Camera::pinhole(290.0, 290.0, 160.0, 120.0, 320, 240, 2, 0.1, 5.0).unwrap();
    let (t, m) = (50, 10);
    let poses: Vec<Affine> = (0..t * m)
        .map(|k| pose(0.37 * k as f64, [0.0, 0.0, 0.9 + 0.001 * k as f64]))
        .collect();
    let plate_v = [
        -0.03, -0.03, 0.0, 0.03, -0.03, 0.0, 0.03, 0.03, 0.0, -0.03, 0.03, 0.0,
    ];
    let plate = TriMesh::new(&plate_v, &[0, 1, 2, 0, 2, 3]).unwrap();
    let occ_poses: Vec<Affine> = (0..t * m).map(|_| pose(0.0, [0.01, 0.0, 0.75])).collect();
    let occ = [Occluder {
        mesh: &plate,
        camera_from_occluder: &occ_poses,
    }];
    let opts = VisibilityOptions {
        footprint: true,
        keep_points: false,
        face_vertices: false,
    };
    let mut g = c.benchmark_group("visible_50x10_stride2");
    g.sample_size(10).throughput(Throughput::Elements(
        (cam2.rows() * cam2.cols() * t * m) as u64,
    ));
    g.bench_function("with occluder", |b| {
        b.iter(|| {
            black_box(visible(&mesh, &cam2, &poses, t, &occ, Target::FaceVertex, opts).unwrap())
        })
    });
    // The planner's target: the nearest of 256 candidate points (every 8th vertex here), by a
    // k-d tree search per hit against the hit face's precomputed shortlist (same indices).
    let cand: Vec<f64> = mesh
        .vertices()
        .iter()
        .step_by((mesh.vertices().len() / 256).max(1))
        .flatten()
        .copied()
        .collect();
    let kd = KdTree::new(&cand).unwrap();
    let fc = FaceCandidates::new(&mesh, &cand).unwrap();
    for (name, target) in [
        ("nearest of 256, k-d tree", Target::NearestPoint(&kd)),
        ("nearest of 256, face lists", Target::FaceCandidates(&fc)),
    ] {
        g.bench_function(name, |b| {
            b.iter(|| black_box(visible(&mesh, &cam2, &poses, t, &occ, target, opts).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(group, benches);
criterion_main!(group);

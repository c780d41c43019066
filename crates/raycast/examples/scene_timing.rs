use raycast::*;
use std::sync::Arc;
fn main() {
    // a fine sphere-ish grid mesh: n x n quads on a 0.3 m square
    let n = 300;
    let mut v = Vec::new();
    let mut f = Vec::new();
    for i in 0..=n {
        for j in 0..=n {
            let x = i as f64 / n as f64 * 0.3 - 0.15;
            let y = j as f64 / n as f64 * 0.3 - 0.15;
            v.extend_from_slice(&[x, y, 0.02 * (x * 40.0).sin()]);
        }
    }
    for i in 0..n {
        for j in 0..n {
            let a = (i * (n + 1) + j) as i64;
            let b = a + 1;
            let c = a + (n + 1) as i64;
            let d = c + 1;
            f.extend_from_slice(&[a, b, c, b, d, c]);
        }
    }
    let m = Arc::new(TriMesh::new(&v, &f).unwrap());
    let k = 8;
    let scene = Scene::new(vec![m.clone(); k]).unwrap();
    let cam = Camera::pinhole(580.0, 580.0, 319.5, 239.5, 640, 480, 1, 0.4, 3.5).unwrap();
    let poses: Vec<Affine> = (0..k)
        .map(|i| {
            let mut a = Affine::identity();
            a.m[0][3] = -0.6 + 1.2 * i as f64 / k as f64;
            a.m[2][3] = 1.5;
            a
        })
        .collect();
    for _ in 0..10 {
        let t = std::time::Instant::now();
        let img = scene.render(&cam, &Affine::identity(), &poses).unwrap();
        let dt = t.elapsed();
        println!(
            "render {:?} faces {} hit {}",
            dt,
            f.len() / 3 * k,
            img.instance.iter().filter(|&&x| x >= 0).count()
        );
        let t = std::time::Instant::now();
        if std::env::var("K").is_err() {
            continue;
        }
        let fr = kinect_frame(
            &scene,
            &cam,
            &Affine::identity(),
            &poses,
            &KinectParams::default(),
            1,
        )
        .unwrap();
        println!(
            "kinect {:?} valid {}",
            t.elapsed(),
            fr.depth.iter().filter(|d| d.is_finite()).count()
        );
    }
}

//! A compact binned-SAH bounding volume hierarchy over triangles, with Möller–Trumbore tests.
//!
//! Node boxes are stored as `f32` rounded outwards (plus a small pad), so a node is 32 bytes and
//! two siblings share a cache line; every test is computed in `f64`, so the boxes are strictly
//! conservative and hit distances carry full double precision.

use std::ops::{ControlFlow, Range};

use arrayvec::ArrayVec;

use crate::geom::{add, cross, dot, norm, scale, sub, Aabb, Vec3};

/// Bins per axis for the SAH sweep.
const BINS: usize = 16;
/// Leaves never hold more triangles than this.
const MAX_LEAF: usize = 8;
/// Below this depth the builder uses the SAH; deeper it splits at the median (bounds depth).
const SAH_DEPTH: u32 = 48;
/// Traversal stack size; the builder guarantees depth < this.
const STACK: usize = 128;
/// SAH cost of one traversal step relative to one triangle test.
const C_TRAV: f64 = 1.0;

#[derive(Clone, Copy, Debug)]
#[repr(C)]
struct Node {
    bmin: [f32; 3],
    /// Internal: index of the left child (right = left + 1). Leaf: first triangle.
    start: u32,
    bmax: [f32; 3],
    /// 0 for an internal node, else the number of triangles in the leaf.
    count: u32,
}

/// A triangle prepared for Möller–Trumbore: `v0`, edges `e1 = v1 - v0`, `e2 = v2 - v0`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Tri {
    pub v0: Vec3,
    pub e1: Vec3,
    pub e2: Vec3,
    /// |det| below `det_eps * |d|` counts as a ray parallel to the triangle's plane.
    pub det_eps: f64,
}

impl Tri {
    /// The point of the triangle nearest to `p` (Ericson, Real-Time Collision Detection,
    /// Section 5.1.5: Voronoi regions of the vertices, then of the edges, then the face).
    #[inline(always)]
    pub fn closest_point(&self, p: Vec3) -> Vec3 {
        let (a, ab, ac) = (self.v0, self.e1, self.e2);
        let ap = sub(p, a);
        let (d1, d2) = (dot(ab, ap), dot(ac, ap));
        if d1 <= 0.0 && d2 <= 0.0 {
            return a;
        }
        let bp = sub(ap, ab);
        let (d3, d4) = (dot(ab, bp), dot(ac, bp));
        if d3 >= 0.0 && d4 <= d3 {
            return add(a, ab);
        }
        let vc = d1 * d4 - d3 * d2;
        if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            return add(a, scale(ab, d1 / (d1 - d3)));
        }
        let cp = sub(ap, ac);
        let (d5, d6) = (dot(ab, cp), dot(ac, cp));
        if d6 >= 0.0 && d5 <= d6 {
            return add(a, ac);
        }
        let vb = d5 * d2 - d1 * d6;
        if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
            return add(a, scale(ac, d2 / (d2 - d6)));
        }
        let va = d3 * d6 - d5 * d4;
        if va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0 {
            let b = add(a, ab);
            return add(b, scale(sub(ac, ab), (d4 - d3) / ((d4 - d3) + (d5 - d6))));
        }
        let denom = 1.0 / (va + vb + vc);
        add(a, add(scale(ab, vb * denom), scale(ac, vc * denom)))
    }

    pub fn new(a: Vec3, b: Vec3, c: Vec3) -> Self {
        let e1 = sub(b, a);
        let e2 = sub(c, a);
        let n = norm(cross(e1, e2));
        Tri {
            v0: a,
            e1,
            e2,
            det_eps: (1e-12 * n).max(1e-14 * norm(e1) * norm(e2)),
        }
    }

    /// Möller–Trumbore; returns `(t, u, v)` with `tmin <= t < tlim`, edges inclusive.
    #[inline(always)]
    pub fn intersect(
        &self,
        o: Vec3,
        d: Vec3,
        dlen: f64,
        tmin: f64,
        tlim: f64,
    ) -> Option<(f64, f64, f64)> {
        let pvec = cross(d, self.e2);
        let det = dot(self.e1, pvec);
        // Also rejects NaN.
        if !(det.abs() > self.det_eps * dlen) {
            return None;
        }
        let inv = 1.0 / det;
        let tvec = sub(o, self.v0);
        let u = dot(tvec, pvec) * inv;
        if !(0.0..=1.0).contains(&u) {
            return None;
        }
        let qvec = cross(tvec, self.e1);
        let v = dot(d, qvec) * inv;
        if v < 0.0 || u + v > 1.0 {
            return None;
        }
        let t = dot(self.e2, qvec) * inv;
        if t >= tmin && t < tlim {
            Some((t, u, v))
        } else {
            None
        }
    }
}

/// Largest f32 <= x (x finite).
fn f32_down(x: f64) -> f32 {
    let f = x as f32;
    if (f as f64) <= x {
        f
    } else if f > 0.0 {
        f32::from_bits(f.to_bits() - 1)
    } else if f == 0.0 {
        -f32::from_bits(1)
    } else {
        f32::from_bits(f.to_bits() + 1)
    }
}

/// Smallest f32 >= x (x finite).
fn f32_up(x: f64) -> f32 {
    -f32_down(-x)
}

/// Ray data reused across box tests.
#[derive(Clone, Copy)]
pub(crate) struct RayInv {
    pub o: Vec3,
    pub d: Vec3,
    /// `1 / d`, clamped to `+-1e30` so that slab products never make `0 * inf = NaN`.
    pub inv: Vec3,
    pub dlen: f64,
}

#[inline(always)]
fn safe_inv(x: f64) -> f64 {
    let i = 1.0 / x;
    if i.abs() > 1e30 {
        1e30f64.copysign(i)
    } else {
        i
    }
}

impl RayInv {
    #[inline(always)]
    pub fn new(o: Vec3, d: Vec3) -> Self {
        RayInv {
            o,
            d,
            inv: [safe_inv(d[0]), safe_inv(d[1]), safe_inv(d[2])],
            dlen: norm(d),
        }
    }
}

/// `min` as one `minsd`: returns `b` when either operand is NaN.
#[inline(always)]
fn fmin(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}

/// `max` as one `maxsd`: returns `b` when either operand is NaN.
#[inline(always)]
fn fmax(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}

/// Slab test; entry parameter if the box overlaps `[tmin, tmax]`, else +inf. With finite,
/// validated rays and clamped `inv` no operand is NaN, so `fmin`/`fmax` are plain min/max.
#[inline(always)]
fn hit_box(n: &Node, r: &RayInv, tmin: f64, tmax: f64) -> f64 {
    let ax = (n.bmin[0] as f64 - r.o[0]) * r.inv[0];
    let bx = (n.bmax[0] as f64 - r.o[0]) * r.inv[0];
    let ay = (n.bmin[1] as f64 - r.o[1]) * r.inv[1];
    let by = (n.bmax[1] as f64 - r.o[1]) * r.inv[1];
    let az = (n.bmin[2] as f64 - r.o[2]) * r.inv[2];
    let bz = (n.bmax[2] as f64 - r.o[2]) * r.inv[2];
    let t0 = fmax(fmax(fmin(ax, bx), fmin(ay, by)), fmax(fmin(az, bz), tmin));
    let t1 = fmin(fmin(fmax(ax, bx), fmax(ay, by)), fmin(fmax(az, bz), tmax));
    if t0 <= t1 {
        t0
    } else {
        f64::INFINITY
    }
}

/// The hierarchy plus its triangles in leaf order.
#[derive(Clone, Debug)]
pub(crate) struct Bvh {
    nodes: Vec<Node>,
    pub tris: Vec<Tri>,
    /// Original face index of each entry of `tris`.
    pub tri_face: Vec<u32>,
}

/// A closest hit inside the BVH: parameter, barycentrics and original face index.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct RawHit {
    pub t: f64,
    pub u: f64,
    pub v: f64,
    pub face: u32,
}

struct Task {
    node: usize,
    start: usize,
    end: usize,
    depth: u32,
}

impl Bvh {
    /// Build over `tris` (with their original face ids). `tris` must be non-empty.
    pub fn build(tris: Vec<Tri>, faces: Vec<u32>) -> Bvh {
        let n = tris.len();
        let boxes: Vec<Aabb> = tris
            .iter()
            .map(|t| {
                let mut b = Aabb::empty();
                b.grow(t.v0);
                b.grow(crate::geom::add(t.v0, t.e1));
                b.grow(crate::geom::add(t.v0, t.e2));
                b
            })
            .collect();
        let cent: Vec<Vec3> = boxes
            .iter()
            .map(|b| {
                [
                    0.5 * (b.min[0] + b.max[0]),
                    0.5 * (b.min[1] + b.max[1]),
                    0.5 * (b.min[2] + b.max[2]),
                ]
            })
            .collect();
        let mut idx: Vec<u32> = (0..n as u32).collect();
        let mut node_boxes: Vec<Aabb> = vec![Aabb::empty()];
        let mut nodes: Vec<Node> = vec![Node {
            bmin: [0.0; 3],
            start: 0,
            bmax: [0.0; 3],
            count: 0,
        }];
        let mut stack = vec![Task {
            node: 0,
            start: 0,
            end: n,
            depth: 0,
        }];
        while let Some(task) = stack.pop() {
            let prims = &mut idx[task.start..task.end];
            let mut bb = Aabb::empty();
            let mut cb = Aabb::empty();
            for &i in prims.iter() {
                bb.merge(&boxes[i as usize]);
                cb.grow(cent[i as usize]);
            }
            node_boxes[task.node] = bb;
            let count = prims.len();
            let make_leaf = |nodes: &mut Vec<Node>| {
                nodes[task.node].start = task.start as u32;
                nodes[task.node].count = count as u32;
            };
            if count <= 2 {
                make_leaf(&mut nodes);
                continue;
            }
            let mid = if task.depth < SAH_DEPTH {
                match sah_split(prims, &boxes, &cent, &cb, bb.half_area()) {
                    Some((mid, cost)) => {
                        if cost >= count as f64 && count <= MAX_LEAF {
                            make_leaf(&mut nodes);
                            continue;
                        }
                        Some(mid)
                    }
                    None => None,
                }
            } else {
                None
            };
            let mid = match mid {
                Some(m) => m,
                None => {
                    if count <= MAX_LEAF {
                        make_leaf(&mut nodes);
                        continue;
                    }
                    median_split(prims, &cent, &cb)
                }
            };
            let left = nodes.len();
            for _ in 0..2 {
                nodes.push(Node {
                    bmin: [0.0; 3],
                    start: 0,
                    bmax: [0.0; 3],
                    count: 0,
                });
                node_boxes.push(Aabb::empty());
            }
            nodes[task.node].start = left as u32;
            nodes[task.node].count = 0;
            stack.push(Task {
                node: left + 1,
                start: task.start + mid,
                end: task.end,
                depth: task.depth + 1,
            });
            stack.push(Task {
                node: left,
                start: task.start,
                end: task.start + mid,
                depth: task.depth + 1,
            });
        }
        // Conservative f32 boxes: a relative pad against rounding in the slab test, then
        // outward rounding.
        let root = node_boxes[0];
        let ext = (0..3)
            .map(|k| {
                (root.max[k] - root.min[k])
                    .abs()
                    .max(root.max[k].abs())
                    .max(root.min[k].abs())
            })
            .fold(0.0f64, f64::max);
        let pad = 1e-9 * ext + 1e-300;
        for (nd, b) in nodes.iter_mut().zip(node_boxes.iter()) {
            for k in 0..3 {
                nd.bmin[k] = f32_down(b.min[k] - pad);
                nd.bmax[k] = f32_up(b.max[k] + pad);
            }
        }
        let tris_ord = idx.iter().map(|&i| tris[i as usize]).collect();
        let face_ord = idx.iter().map(|&i| faces[i as usize]).collect();
        Bvh {
            nodes,
            tris: tris_ord,
            tri_face: face_ord,
        }
    }

    /// The one traversal every query runs on (the shape of parry's `Bvh::find_best`): front to
    /// back along the ray, skipping every subtree whose box the ray enters at or beyond `*tlim`.
    ///
    /// `leaf` is the query: it gets the range of [`Bvh::tris`] in a leaf the ray reaches and
    /// the current limit, which it lowers when it finds a nearer hit (so later boxes are pruned
    /// against it); it returns [`ControlFlow::Break`] to end the traversal early (any-hit),
    /// whose value is returned.
    #[inline(always)]
    pub fn traverse<B>(
        &self,
        r: &RayInv,
        tmin: f64,
        tlim: &mut f64,
        mut leaf: impl FnMut(Range<usize>, &mut f64) -> ControlFlow<B>,
    ) -> Option<B> {
        if hit_box(&self.nodes[0], r, tmin, *tlim) == f64::INFINITY {
            return None;
        }
        // Far children still to visit, with the ray parameter where the ray enters them. An
        // ArrayVec is not filled per ray: a zero-filled [(u32, f64); 128] (2 KiB per ray) measured
        // ~0.8x on the planner workload of benches/bench_raycast.py (noisy, load 13).
        let mut stack = ArrayVec::<(u32, f64), STACK>::new();
        let mut node = 0usize;
        loop {
            let nd = &self.nodes[node];
            if nd.count > 0 {
                let s = nd.start as usize;
                if let ControlFlow::Break(b) = leaf(s..s + nd.count as usize, tlim) {
                    return Some(b);
                }
            } else {
                let l = nd.start as usize;
                let tl = hit_box(&self.nodes[l], r, tmin, *tlim);
                let tr = hit_box(&self.nodes[l + 1], r, tmin, *tlim);
                match (tl < f64::INFINITY, tr < f64::INFINITY) {
                    (true, true) => {
                        let (near, far, tfar) = if tl <= tr {
                            (l, l + 1, tr)
                        } else {
                            (l + 1, l, tl)
                        };
                        stack.push((far as u32, tfar));
                        node = near;
                        continue;
                    }
                    (true, false) => {
                        node = l;
                        continue;
                    }
                    (false, true) => {
                        node = l + 1;
                        continue;
                    }
                    (false, false) => {}
                }
            }
            // Pop the next subtree the ray enters before the current limit.
            loop {
                let (n, t) = stack.pop()?;
                if t < *tlim {
                    node = n as usize;
                    break;
                }
            }
        }
    }

    /// The triangle nearest to `p` (index into [`Bvh::tris`]) and its squared distance, among
    /// those closer than `sqrt(limit_sq)`: depth first, the nearer child box first, pruning
    /// every box at or beyond the best distance found (boxes are rounded outwards, so the
    /// pruning never drops the nearest triangle).
    pub fn nearest(&self, p: Vec3, limit_sq: f64) -> Option<(usize, f64)> {
        let mut best = (usize::MAX, limit_sq);
        if box_dist_sq(&self.nodes[0], p) >= best.1 {
            return None;
        }
        let mut stack = ArrayVec::<(u32, f64), STACK>::new();
        let mut node = 0usize;
        loop {
            let nd = &self.nodes[node];
            if nd.count > 0 {
                let s = nd.start as usize;
                for i in s..s + nd.count as usize {
                    let d = sub(self.tris[i].closest_point(p), p);
                    let d_sq = dot(d, d);
                    if d_sq < best.1 {
                        best = (i, d_sq);
                    }
                }
            } else {
                let l = nd.start as usize;
                let (dl, dr) = (
                    box_dist_sq(&self.nodes[l], p),
                    box_dist_sq(&self.nodes[l + 1], p),
                );
                let (near, far, dn, df) = if dl <= dr {
                    (l, l + 1, dl, dr)
                } else {
                    (l + 1, l, dr, dl)
                };
                if dn < best.1 {
                    if df < best.1 {
                        stack.push((far as u32, df));
                    }
                    node = near;
                    continue;
                }
            }
            loop {
                match stack.pop() {
                    None => return (best.0 != usize::MAX).then_some(best),
                    Some((n, d)) if d < best.1 => {
                        node = n as usize;
                        break;
                    }
                    Some(_) => {}
                }
            }
        }
    }

    /// Closest hit with `tmin <= t < tlim`.
    #[inline]
    pub fn closest(&self, r: &RayInv, tmin: f64, tlim: f64) -> Option<RawHit> {
        let mut best_t = tlim;
        let mut best = None;
        self.traverse::<()>(r, tmin, &mut best_t, |tris, lim| {
            for i in tris {
                if let Some((t, u, v)) = self.tris[i].intersect(r.o, r.d, r.dlen, tmin, *lim) {
                    *lim = t;
                    best = Some((i, u, v));
                }
            }
            ControlFlow::Continue(())
        });
        best.map(|(i, u, v)| RawHit {
            t: best_t,
            u,
            v,
            face: self.tri_face[i],
        })
    }

    /// Whether any triangle is hit with `tmin <= t < tlim` (stops at the first one found).
    #[inline]
    pub fn any(&self, r: &RayInv, tmin: f64, tlim: f64) -> bool {
        let mut lim = tlim;
        self.traverse(r, tmin, &mut lim, |tris, lim| {
            let hit = tris.into_iter().any(|i| {
                self.tris[i]
                    .intersect(r.o, r.d, r.dlen, tmin, *lim)
                    .is_some()
            });
            if hit {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .is_some()
    }
}

/// Squared distance from `p` to a node's box (0 inside).
#[inline(always)]
fn box_dist_sq(nd: &Node, p: Vec3) -> f64 {
    let mut d_sq = 0.0;
    for k in 0..3 {
        let (lo, hi) = (nd.bmin[k] as f64, nd.bmax[k] as f64);
        let e = (lo - p[k]).max(p[k] - hi).max(0.0);
        d_sq += e * e;
    }
    d_sq
}

/// Binned SAH over all three axes. Returns the partition point and the split's cost in units of
/// triangle tests (comparable to `count` for a leaf), or `None` if no axis separates.
fn sah_split(
    prims: &mut [u32],
    boxes: &[Aabb],
    cent: &[Vec3],
    cb: &Aabb,
    parent_area: f64,
) -> Option<(usize, f64)> {
    let mut best: Option<(usize, usize, f64)> = None; // (axis, split bin, cost)
    for axis in 0..3 {
        let lo = cb.min[axis];
        let ext = cb.max[axis] - lo;
        if !(ext > 0.0) {
            continue;
        }
        let k = BINS as f64 / ext;
        let mut bin_box = [Aabb::empty(); BINS];
        let mut bin_n = [0usize; BINS];
        for &i in prims.iter() {
            let b = (((cent[i as usize][axis] - lo) * k) as usize).min(BINS - 1);
            bin_n[b] += 1;
            bin_box[b].merge(&boxes[i as usize]);
        }
        // Sweep from the right to get suffix areas and counts.
        let mut right_area = [0.0; BINS];
        let mut right_n = [0usize; BINS];
        let mut acc = Aabb::empty();
        let mut acc_n = 0;
        for b in (1..BINS).rev() {
            acc.merge(&bin_box[b]);
            acc_n += bin_n[b];
            right_area[b] = acc.half_area();
            right_n[b] = acc_n;
        }
        let mut acc = Aabb::empty();
        let mut acc_n = 0;
        for b in 1..BINS {
            acc.merge(&bin_box[b - 1]);
            acc_n += bin_n[b - 1];
            if acc_n == 0 || right_n[b] == 0 {
                continue;
            }
            let cost = C_TRAV
                + (acc.half_area() * acc_n as f64 + right_area[b] * right_n[b] as f64)
                    / parent_area.max(1e-300);
            if best.is_none_or(|(_, _, c)| cost < c) {
                best = Some((axis, b, cost));
            }
        }
    }
    let (axis, split, cost) = best?;
    let lo = cb.min[axis];
    let k = BINS as f64 / (cb.max[axis] - lo);
    let mid = partition(prims, |i| {
        (((cent[i as usize][axis] - lo) * k) as usize).min(BINS - 1) < split
    });
    if mid == 0 || mid == prims.len() {
        return None;
    }
    Some((mid, cost))
}

/// Split at the median centroid along the widest centroid axis.
fn median_split(prims: &mut [u32], cent: &[Vec3], cb: &Aabb) -> usize {
    let ext = sub(cb.max, cb.min);
    let axis = if ext[0] >= ext[1] && ext[0] >= ext[2] {
        0
    } else if ext[1] >= ext[2] {
        1
    } else {
        2
    };
    let mid = prims.len() / 2;
    prims.select_nth_unstable_by(mid, |&a, &b| {
        cent[a as usize][axis].total_cmp(&cent[b as usize][axis])
    });
    mid
}

/// In-place partition; returns the number of elements for which `pred` holds (moved first).
fn partition(v: &mut [u32], pred: impl Fn(u32) -> bool) -> usize {
    let mut i = 0;
    for j in 0..v.len() {
        if pred(v[j]) {
            v.swap(i, j);
            i += 1;
        }
    }
    i
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_is_nearer_than_every_sample_of_the_triangle() {
        let t = Tri::new([0.1, -0.2, 0.3], [1.0, 0.2, -0.1], [-0.3, 0.9, 0.4]);
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 4.0 - 2.0
        };
        let n = 40;
        for _ in 0..300 {
            let p = [rnd(), rnd(), rnd()];
            let dq = norm(sub(t.closest_point(p), p));
            for i in 0..=n {
                for j in 0..=(n - i) {
                    let (u, v) = (i as f64 / n as f64, j as f64 / n as f64);
                    let s = add(t.v0, add(scale(t.e1, u), scale(t.e2, v)));
                    assert!(dq <= norm(sub(s, p)) + 1e-12);
                }
            }
        }
    }

    #[test]
    fn outward_rounding_brackets() {
        for &x in &[
            0.0,
            1.0,
            -1.0,
            0.1,
            -0.1,
            1e-30,
            -1e-30,
            123.456789,
            -98765.4321,
        ] {
            assert!((f32_down(x) as f64) <= x);
            assert!((f32_up(x) as f64) >= x);
        }
    }

    #[test]
    fn triangle_edges_inclusive_and_parallel_rejected() {
        let t = Tri::new([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        let d = [0.0, 0.0, -1.0];
        // Interior, on an edge, on a vertex, outside.
        assert!(t
            .intersect([0.25, 0.25, 1.0], d, 1.0, 0.0, f64::INFINITY)
            .is_some());
        assert!(t
            .intersect([0.5, 0.0, 1.0], d, 1.0, 0.0, f64::INFINITY)
            .is_some());
        assert!(t
            .intersect([0.0, 0.0, 1.0], d, 1.0, 0.0, f64::INFINITY)
            .is_some());
        assert!(t
            .intersect([0.6, 0.6, 1.0], d, 1.0, 0.0, f64::INFINITY)
            .is_none());
        // In the plane: parallel, no hit.
        assert!(t
            .intersect([-1.0, 0.25, 0.0], [1.0, 0.0, 0.0], 1.0, 0.0, f64::INFINITY)
            .is_none());
        // Behind the origin and beyond tlim.
        assert!(t
            .intersect([0.25, 0.25, -1.0], d, 1.0, 0.0, f64::INFINITY)
            .is_none());
        assert!(t.intersect([0.25, 0.25, 1.0], d, 1.0, 0.0, 0.5).is_none());
        let (tt, u, v) = t
            .intersect([0.25, 0.5, 2.0], d, 1.0, 0.0, f64::INFINITY)
            .unwrap();
        assert_eq!((tt, u, v), (2.0, 0.25, 0.5));
    }
}

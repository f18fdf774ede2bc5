//! Ray casting against axis-aligned boxes, axis-aligned cylinders and axis-aligned ellipsoids,
//! accelerated by a bounding-volume hierarchy. All coordinates are in the scene (world) frame,
//! metres.

use nalgebra::{Point3, Vector3};

/// A ray `origin + t·dir` with `dir` of unit length (so `t` is a distance in metres).
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Point3<f64>,
    pub dir: Vector3<f64>,
    inv_dir: Vector3<f64>,
}

impl Ray {
    /// `dir` is normalised here.
    pub fn new(origin: Point3<f64>, dir: Vector3<f64>) -> Self {
        let dir = dir.normalize();
        Self { origin, dir, inv_dir: dir.map(|d| 1.0 / d) }
    }

    pub fn at(&self, t: f64) -> Point3<f64> {
        self.origin + self.dir * t
    }
}

/// A solid primitive. Only the outside is visible: a ray starting inside a shape does not hit it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Axis-aligned box `[min, max]`.
    Box { min: Point3<f64>, max: Point3<f64> },
    /// Cylinder whose axis is parallel to coordinate axis `axis` (0 = x, 1 = y, 2 = z), through
    /// `center` (its coordinate along `axis` is ignored), spanning `[lo, hi]` along the axis.
    Cylinder { axis: usize, center: Point3<f64>, radius: f64, lo: f64, hi: f64 },
    /// Axis-aligned ellipsoid.
    Ellipsoid { center: Point3<f64>, radii: Vector3<f64> },
}

/// Where a ray meets a shape: the distance and the outward unit normal there.
#[derive(Debug, Clone, Copy)]
pub struct ShapeHit {
    pub t: f64,
    pub normal: Vector3<f64>,
}

impl Shape {
    /// Axis-aligned bounds.
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        match *self {
            Shape::Box { min, max } => (min, max),
            Shape::Cylinder { axis, center, radius, lo, hi } => {
                let mut min = center - Vector3::repeat(radius);
                let mut max = center + Vector3::repeat(radius);
                min[axis] = lo;
                max[axis] = hi;
                (min, max)
            }
            Shape::Ellipsoid { center, radii } => (center - radii, center + radii),
        }
    }

    /// The first entry of `ray` into the shape with `t` in `(t_min, t_max)`.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<ShapeHit> {
        match *self {
            Shape::Box { min, max } => {
                let (t, axis) = slab_entry(ray, &min, &max, t_min, t_max)?;
                let mut normal = Vector3::zeros();
                normal[axis] = -ray.dir[axis].signum();
                Some(ShapeHit { t, normal })
            }
            Shape::Cylinder { axis, center, radius, lo, hi } => {
                cylinder(ray, axis, &center, radius, lo, hi, t_min, t_max)
            }
            Shape::Ellipsoid { center, radii } => {
                let o = (ray.origin - center).component_div(&radii);
                let d = ray.dir.component_div(&radii);
                let (a, b, c) = (d.dot(&d), o.dot(&d), o.dot(&o) - 1.0);
                // Outside only (c > 0): the nearer root is the entry.
                if c <= 0.0 {
                    return None;
                }
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if !(t > t_min && t < t_max) {
                    return None;
                }
                let p = ray.at(t) - center;
                let normal = p.component_div(&radii.component_mul(&radii)).normalize();
                Some(ShapeHit { t, normal })
            }
        }
    }
}

/// Entry distance and entry axis of the slab test, `None` for a miss or a ray starting inside.
fn slab_entry(
    ray: &Ray,
    min: &Point3<f64>,
    max: &Point3<f64>,
    t_min: f64,
    t_max: f64,
) -> Option<(f64, usize)> {
    let mut t0 = f64::NEG_INFINITY;
    let mut t1 = t_max;
    let mut axis = 0;
    for a in 0..3 {
        let inv = ray.inv_dir[a];
        let mut tn = (min[a] - ray.origin[a]) * inv;
        let mut tf = (max[a] - ray.origin[a]) * inv;
        if tn > tf {
            std::mem::swap(&mut tn, &mut tf);
        }
        // NaN (a ray in a slab's boundary plane, 0·∞) compares false and is skipped.
        if tn > t0 {
            t0 = tn;
            axis = a;
        }
        if tf < t1 {
            t1 = tf;
        }
    }
    (t0 <= t1 && t0 > t_min).then_some((t0, axis))
}

/// Whether `ray` crosses the box anywhere in `(t_min, t_max)` (inside counts).
fn slab_overlaps(ray: &Ray, min: &[f64; 3], max: &[f64; 3], t_min: f64, t_max: f64) -> Option<f64> {
    let mut t0 = t_min;
    let mut t1 = t_max;
    for a in 0..3 {
        let inv = ray.inv_dir[a];
        let mut tn = (min[a] - ray.origin[a]) * inv;
        let mut tf = (max[a] - ray.origin[a]) * inv;
        if tn > tf {
            std::mem::swap(&mut tn, &mut tf);
        }
        if tn > t0 {
            t0 = tn;
        }
        if tf < t1 {
            t1 = tf;
        }
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}

fn cylinder(
    ray: &Ray,
    axis: usize,
    center: &Point3<f64>,
    radius: f64,
    lo: f64,
    hi: f64,
    t_min: f64,
    t_max: f64,
) -> Option<ShapeHit> {
    let (i, j) = ((axis + 1) % 3, (axis + 2) % 3);
    let (ox, oy) = (ray.origin[i] - center[i], ray.origin[j] - center[j]);
    let (dx, dy) = (ray.dir[i], ray.dir[j]);
    let ok = ray.origin[axis];
    let dk = ray.dir[axis];
    let mut best: Option<ShapeHit> = None;
    let mut consider = |t: f64, normal: Vector3<f64>| {
        if t > t_min && t < t_max && best.is_none_or(|b| t < b.t) {
            best = Some(ShapeHit { t, normal });
        }
    };
    // The side, entered from outside the infinite cylinder.
    let c = ox * ox + oy * oy - radius * radius;
    let a = dx * dx + dy * dy;
    if c > 0.0 && a > 0.0 {
        let b = ox * dx + oy * dy;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let k = ok + t * dk;
            if (lo..=hi).contains(&k) {
                let mut n = Vector3::zeros();
                n[i] = (ox + t * dx) / radius;
                n[j] = (oy + t * dy) / radius;
                consider(t, n);
            }
        }
    }
    // The caps, entered from beyond them.
    if dk != 0.0 {
        for (plane, sign, outside) in [(lo, -1.0, ok < lo), (hi, 1.0, ok > hi)] {
            if outside {
                let t = (plane - ok) / dk;
                let (px, py) = (ox + t * dx, oy + t * dy);
                if px * px + py * py <= radius * radius {
                    let mut n = Vector3::zeros();
                    n[axis] = sign;
                    consider(t, n);
                }
            }
        }
    }
    best
}

#[derive(Debug, Clone, Copy)]
struct Node {
    min: [f64; 3],
    max: [f64; 3],
    /// Leaf: first primitive index into `order`; inner: index of the left child (right = +1).
    first: u32,
    /// Number of primitives in a leaf, 0 for an inner node.
    count: u32,
}

/// Primitives per leaf: small leaves are cheapest for the few hundred shapes of a street.
const LEAF_SIZE: usize = 2;
/// Traversal stack size; the tree is balanced (median splits), so depth ≈ log2(n/LEAF_SIZE).
const STACK_SIZE: usize = 64;

/// A bounding-volume hierarchy over shapes (median split on the longest centroid axis).
#[derive(Debug, Clone)]
pub struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

/// The nearest hit: shape index, distance and outward normal.
#[derive(Debug, Clone, Copy)]
pub struct BvhHit {
    /// Index into the shapes the tree was built over.
    pub index: usize,
    /// Distance along the ray, metres.
    pub t: f64,
    /// Outward unit normal at the hit.
    pub normal: Vector3<f64>,
}

impl Bvh {
    /// Builds the tree over `shapes`; the same slice must be passed to the queries.
    pub fn build(shapes: &[Shape]) -> Self {
        let bounds: Vec<_> = shapes.iter().map(Shape::bounds).collect();
        let mut order: Vec<u32> = (0..shapes.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * shapes.len().max(1));
        nodes.push(Node { min: [0.0; 3], max: [0.0; 3], first: 0, count: 0 });
        if !shapes.is_empty() {
            build_node(&mut nodes, 0, &bounds, &mut order, 0);
        }
        Self { nodes, order }
    }

    /// The nearest entry of `ray` into any shape with `t` in `(t_min, t_max)`.
    pub fn intersect(
        &self,
        shapes: &[Shape],
        ray: &Ray,
        t_min: f64,
        mut t_max: f64,
    ) -> Option<BvhHit> {
        if self.order.is_empty() {
            return None;
        }
        let mut best = None;
        let mut stack = [0u32; STACK_SIZE];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if slab_overlaps(ray, &node.min, &node.max, t_min, t_max).is_none() {
                continue;
            }
            if node.count > 0 {
                let start = node.first as usize;
                for &index in &self.order[start..start + node.count as usize] {
                    if let Some(hit) = shapes[index as usize].intersect(ray, t_min, t_max) {
                        t_max = hit.t;
                        best = Some(BvhHit { index: index as usize, t: hit.t, normal: hit.normal });
                    }
                }
            } else {
                let (l, r) = (node.first, node.first + 1);
                let tl = self.entry(l as usize, ray, t_min, t_max);
                let tr = self.entry(r as usize, ray, t_min, t_max);
                // Push the farther child first so the nearer one is searched first.
                let mut push = |i: u32| {
                    if top < STACK_SIZE {
                        stack[top] = i;
                        top += 1;
                    }
                };
                match (tl, tr) {
                    (Some(a), Some(b)) if a <= b => {
                        push(r);
                        push(l);
                    }
                    (Some(_), Some(_)) => {
                        push(l);
                        push(r);
                    }
                    (Some(_), None) => push(l),
                    (None, Some(_)) => push(r),
                    (None, None) => {}
                }
            }
        }
        best
    }

    /// Whether any shape is hit with `t` in `(t_min, t_max)` (for shadow rays).
    pub fn occluded(&self, shapes: &[Shape], ray: &Ray, t_min: f64, t_max: f64) -> bool {
        if self.order.is_empty() {
            return false;
        }
        let mut stack = [0u32; STACK_SIZE];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if slab_overlaps(ray, &node.min, &node.max, t_min, t_max).is_none() {
                continue;
            }
            if node.count > 0 {
                let start = node.first as usize;
                for &index in &self.order[start..start + node.count as usize] {
                    if shapes[index as usize].intersect(ray, t_min, t_max).is_some() {
                        return true;
                    }
                }
            } else if top + 2 <= STACK_SIZE {
                stack[top] = node.first;
                stack[top + 1] = node.first + 1;
                top += 2;
            }
        }
        false
    }

    fn entry(&self, node: usize, ray: &Ray, t_min: f64, t_max: f64) -> Option<f64> {
        let n = &self.nodes[node];
        slab_overlaps(ray, &n.min, &n.max, t_min, t_max)
    }
}

fn build_node(
    nodes: &mut Vec<Node>,
    node: usize,
    bounds: &[(Point3<f64>, Point3<f64>)],
    order: &mut [u32],
    offset: usize,
) {
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    let mut cmin = [f64::INFINITY; 3];
    let mut cmax = [f64::NEG_INFINITY; 3];
    for &i in order.iter() {
        let (lo, hi) = &bounds[i as usize];
        for a in 0..3 {
            min[a] = min[a].min(lo[a]);
            max[a] = max[a].max(hi[a]);
            let c = 0.5 * (lo[a] + hi[a]);
            cmin[a] = cmin[a].min(c);
            cmax[a] = cmax[a].max(c);
        }
    }
    if order.len() <= LEAF_SIZE {
        nodes[node] = Node { min, max, first: offset as u32, count: order.len() as u32 };
        return;
    }
    let axis =
        (0..3).max_by(|&a, &b| (cmax[a] - cmin[a]).total_cmp(&(cmax[b] - cmin[b]))).unwrap_or(0);
    let centre = |i: &u32| {
        let (lo, hi) = &bounds[*i as usize];
        lo[axis] + hi[axis]
    };
    // Ties broken by index so the tree (and hence every result) is deterministic.
    order.sort_unstable_by(|a, b| centre(a).total_cmp(&centre(b)).then(a.cmp(b)));
    let mid = order.len() / 2;
    let left = nodes.len();
    nodes.push(Node { min, max, first: 0, count: 0 });
    nodes.push(Node { min, max, first: 0, count: 0 });
    nodes[node] = Node { min, max, first: left as u32, count: 0 };
    let (lo, hi) = order.split_at_mut(mid);
    build_node(nodes, left, bounds, lo, offset);
    build_node(nodes, left + 1, bounds, hi, offset + mid);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// f64 round-off of a quadratic solved at tens of metres.
    const TOL: f64 = 1e-9;

    #[test]
    fn box_hit_distance_and_normal() {
        let b = Shape::Box { min: Point3::new(5.0, -1.0, 0.0), max: Point3::new(7.0, 1.0, 3.0) };
        let ray = Ray::new(Point3::new(0.0, 0.0, 1.0), Vector3::x());
        let hit = b.intersect(&ray, 0.0, 100.0).unwrap();
        assert!((hit.t - 5.0).abs() < TOL && hit.normal == -Vector3::x());
        assert!(b.intersect(&ray, 0.0, 4.0).is_none(), "beyond t_max");
        // From inside nothing is seen.
        let inside = Ray::new(Point3::new(6.0, 0.0, 1.0), Vector3::x());
        assert!(b.intersect(&inside, 0.0, 100.0).is_none());
        // From above, down onto the top face.
        let down = Ray::new(Point3::new(6.0, 0.5, 10.0), -Vector3::z());
        let hit = b.intersect(&down, 0.0, 100.0).unwrap();
        assert!((hit.t - 7.0).abs() < TOL && hit.normal == Vector3::z());
    }

    #[test]
    fn cylinder_side_and_cap() {
        let c = Shape::Cylinder {
            axis: 2,
            center: Point3::new(10.0, 0.0, 0.0),
            radius: 0.5,
            lo: 0.0,
            hi: 4.0,
        };
        let ray = Ray::new(Point3::new(0.0, 0.0, 2.0), Vector3::x());
        let hit = c.intersect(&ray, 0.0, 100.0).unwrap();
        assert!((hit.t - 9.5).abs() < TOL && (hit.normal + Vector3::x()).norm() < TOL);
        let over = Ray::new(Point3::new(0.0, 0.0, 4.5), Vector3::x());
        assert!(c.intersect(&over, 0.0, 100.0).is_none());
        let down = Ray::new(Point3::new(10.2, 0.1, 9.0), -Vector3::z());
        let hit = c.intersect(&down, 0.0, 100.0).unwrap();
        assert!((hit.t - 5.0).abs() < TOL && hit.normal == Vector3::z());
        // A wheel: axis y.
        let w = Shape::Cylinder {
            axis: 1,
            center: Point3::new(3.0, 0.0, 0.3),
            radius: 0.3,
            lo: 1.0,
            hi: 1.2,
        };
        let side = Ray::new(Point3::new(3.0, 5.0, 0.3), -Vector3::y());
        let hit = w.intersect(&side, 0.0, 100.0).unwrap();
        assert!((hit.t - 3.8).abs() < TOL && hit.normal == Vector3::y());
    }

    #[test]
    fn ellipsoid_hit() {
        let e = Shape::Ellipsoid {
            center: Point3::new(0.0, 0.0, 5.0),
            radii: Vector3::new(1.0, 2.0, 3.0),
        };
        let ray = Ray::new(Point3::new(0.0, -10.0, 5.0), Vector3::y());
        let hit = e.intersect(&ray, 0.0, 100.0).unwrap();
        assert!((hit.t - 8.0).abs() < TOL && (hit.normal + Vector3::y()).norm() < TOL);
        let top = Ray::new(Point3::new(0.0, 0.0, 20.0), -Vector3::z());
        assert!((e.intersect(&top, 0.0, 100.0).unwrap().t - 12.0).abs() < TOL);
    }

    #[test]
    fn bvh_agrees_with_brute_force() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let mut shapes = Vec::new();
        for k in 0..300 {
            let c = Point3::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(0.0..10.0),
            );
            let s = Vector3::new(
                rng.random_range(0.2..4.0),
                rng.random_range(0.2..4.0),
                rng.random_range(0.2..4.0),
            );
            shapes.push(match k % 3 {
                0 => Shape::Box { min: c - s, max: c + s },
                1 => Shape::Cylinder {
                    axis: k % 2 * 2,
                    center: c,
                    radius: s.x,
                    lo: c.z - s.z,
                    hi: c.z + s.z,
                },
                _ => Shape::Ellipsoid { center: c, radii: s },
            });
        }
        let bvh = Bvh::build(&shapes);
        let mut hits = 0;
        for _ in 0..2000 {
            let o = Point3::new(
                rng.random_range(-60.0..60.0),
                rng.random_range(-60.0..60.0),
                rng.random_range(0.0..12.0),
            );
            let d = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.3..0.3),
            );
            let ray = Ray::new(o, d);
            let brute = shapes
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.intersect(&ray, 0.0, 200.0).map(|h| (i, h.t)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let fast = bvh.intersect(&shapes, &ray, 0.0, 200.0).map(|h| (h.index, h.t));
            assert_eq!(brute, fast);
            assert_eq!(bvh.occluded(&shapes, &ray, 0.0, 200.0), brute.is_some());
            hits += usize::from(brute.is_some());
        }
        // The test is only meaningful if both hits and misses occur.
        assert!(hits > 200 && hits < 1900, "{hits}");
        assert!(
            Bvh::build(&[])
                .intersect(&[], &Ray::new(Point3::origin(), Vector3::x()), 0.0, 1.0)
                .is_none()
        );
    }
}

//! The procedural street: layout from a seed, materials, and the surface (colour, material,
//! LiDAR reflectance) at any hit point, shared by the camera and the LiDAR so both sensors see
//! the same structure.
//!
//! Scene (world) frame: x along the street, y to the left of +x, z up, metres; the road surface is
//! the plane z = 0 and the street is centred on the origin.

use nalgebra::{Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

use super::config::SceneConfig;
use super::raycast::{Bvh, Ray, Shape};

/// Object id of the sky (no hit) in the id buffers.
pub const SKY_ID: u32 = 0;
/// Object id of the road surface (the carriageway and parking strips of the ground plane).
pub const ROAD_ID: u32 = 1;
/// Object id of the rest of the ground plane (verges, yards, alleys, beyond the street).
pub const TERRAIN_ID: u32 = 2;

/// Ground hits further than this are treated as sky: far beyond any sensor range, and it keeps
/// the horizon band free of numerically degenerate grazing hits.
const GROUND_HORIZON: f64 = 2_000.0;

/// Surface materials. The discriminant is the value stored in the material id buffers
/// (0 = sky).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Material {
    Sky = 0,
    Asphalt,
    LaneMarking,
    Terrain,
    Sidewalk,
    Curb,
    Plaster,
    Brick,
    Concrete,
    Glass,
    Door,
    Roof,
    Metal,
    SignFace,
    CarPaint,
    CarGlass,
    Tire,
    Bark,
    Foliage,
}

impl Material {
    /// Mean LiDAR reflectance in [0, 1] at normal incidence (KITTI-like: paint and signs are
    /// retro-reflective, glass and rubber return little).
    pub fn reflectance(self) -> f64 {
        match self {
            Material::Sky => 0.0,
            Material::Asphalt => 0.12,
            Material::LaneMarking => 0.65,
            Material::Terrain => 0.30,
            Material::Sidewalk => 0.25,
            Material::Curb => 0.32,
            Material::Plaster => 0.40,
            Material::Brick => 0.28,
            Material::Concrete => 0.30,
            Material::Glass => 0.07,
            Material::Door => 0.18,
            Material::Roof => 0.15,
            Material::Metal => 0.35,
            Material::SignFace => 0.95,
            Material::CarPaint => 0.25,
            Material::CarGlass => 0.05,
            Material::Tire => 0.03,
            Material::Bark => 0.20,
            Material::Foliage => 0.42,
        }
    }

    /// Extra probability that a LiDAR return is lost on this material (glass transmits and
    /// mirrors the beam away; foliage lets it through gaps).
    pub fn dropout(self) -> f64 {
        match self {
            Material::Glass | Material::CarGlass => 0.45,
            Material::Foliage => 0.15,
            _ => 0.0,
        }
    }

    /// Relative strength of the texture noise for this material.
    fn noise_gain(self) -> f64 {
        match self {
            Material::Foliage => 2.5,
            Material::Terrain | Material::Bark => 1.6,
            Material::Asphalt => 1.2,
            Material::Glass | Material::CarGlass | Material::CarPaint | Material::SignFace => 0.2,
            _ => 1.0,
        }
    }
}

/// What kind of object an id denotes (index the scene's `objects` with the id).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectKind {
    Sky,
    Road,
    Terrain,
    Sidewalk,
    Building,
    StreetLight,
    Sign,
    Car,
    Tree,
}

/// The look of a building façade; window and door layout is computed per face.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Facade {
    /// Material of the wall between the windows.
    pub wall: Material,
    /// Storey height, metres.
    pub floor_height: f64,
    /// Target bay (window column) width; each face fits a whole number of bays.
    pub bay_width: f64,
    /// Window width as a fraction of the bay.
    pub window_fraction: f64,
    /// Window height and sill height above each floor, metres.
    pub window_height: f64,
    pub sill_height: f64,
    /// Linear RGB of the glass.
    pub glass: [f64; 3],
    /// Which bay of the street face has the door, as a fraction of the face length.
    pub door_at: f64,
    /// Unit xy direction from the building towards its street (the door is on that face).
    pub street_normal: [f64; 2],
}

/// How a primitive's albedo and material vary over its surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    Plain,
    /// Square paving slabs of this size with darker joints.
    Tiles(f64),
    Facade(Facade),
    /// A car cabin: painted roof and pillars, glass elsewhere.
    Cabin,
    /// A van body: painted, with a band of windows from this height (scene z) to just under
    /// the roof.
    Van(f64),
}

/// Material, base albedo (linear RGB) and pattern of a primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Finish {
    pub material: Material,
    pub albedo: [f64; 3],
    pub pattern: Pattern,
}

/// The surface at a hit point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    pub material: Material,
    /// Linear RGB albedo in [0, 1].
    pub albedo: [f64; 3],
    /// Mirror-like fraction (glass, paint) that reflects the sky in the camera image.
    pub specular: f64,
    /// LiDAR reflectance in [0, 1] before incidence falloff and noise.
    pub reflectance: f64,
}

/// What a ray hit.
#[derive(Debug, Clone, Copy)]
pub struct SceneHit {
    /// Distance along the (unit) ray, metres.
    pub t: f64,
    pub point: Point3<f64>,
    /// Outward unit normal, facing the ray.
    pub normal: Vector3<f64>,
    pub object_id: u32,
    /// Primitive index, `None` for the ground plane.
    pub primitive: Option<usize>,
}

/// Road cross-section, for the ground plane's markings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadLayout {
    /// Number of driving lanes and their width, metres.
    pub lanes: usize,
    pub lane_width: f64,
    /// Half width of the driving lanes.
    pub carriageway_half: f64,
    /// Half width of the whole road including the parking strips (curb to curb).
    pub road_half: f64,
    /// Linear RGB of the asphalt and of the off-road ground.
    pub asphalt: [f64; 3],
    pub terrain: [f64; 3],
}

/// A cross street: a two-lane road along y through the scene at `x`, out to
/// `|y| < road_half + CROSS_STREET_LENGTH`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crossing {
    /// Centre line position along the main street, metres.
    pub x: f64,
    /// Half width of its carriageway, metres.
    pub half_width: f64,
    /// Half width including its sidewalks: main-street buildings and furniture keep out.
    pub half_width_with_sidewalks: f64,
}

/// How far cross streets (and the buildings along them) reach away from the main road, metres.
const CROSS_STREET_LENGTH: f64 = 80.0;
/// Smallest distance between two cross streets, metres (a block).
const MIN_BLOCK: f64 = 40.0;

/// A generated street.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Every primitive except the ground plane (z = 0), scene frame.
    pub shapes: Vec<Shape>,
    /// Per shape: its object id and finish.
    pub primitives: Vec<(u32, Finish)>,
    /// Indexed by object id.
    pub objects: Vec<ObjectKind>,
    pub road: RoadLayout,
    /// Cross streets, at right angles to the main street.
    pub crossings: Vec<Crossing>,
    /// Unit vector towards the sun, scene frame.
    pub sun: Vector3<f64>,
    /// Seed of the texture noise.
    pub texture_seed: u64,
    bvh: Bvh,
}

/// SplitMix64 finaliser: decorrelates seeds and lattice coordinates.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// An independent generator for one purpose (`stream`) of one seed, so that e.g. changing the
/// LiDAR resolution never changes the street.
pub(crate) fn stream_rng(seed: u64, stream: u64) -> Pcg64 {
    Pcg64::seed_from_u64(mix64(seed ^ mix64(stream)))
}

fn lattice(seed: u64, x: i64, y: i64, z: i64) -> f64 {
    let h = mix64(seed ^ mix64((x as u64) ^ mix64((y as u64) ^ mix64(z as u64))));
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Trilinear value noise in [0, 1] with smoothstep interpolation.
fn value_noise(seed: u64, p: &Point3<f64>, frequency: f64) -> f64 {
    let q = p.coords * frequency;
    let (fx, fy, fz) = (q.x.floor(), q.y.floor(), q.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let s = |v: f64| v * v * (3.0 - 2.0 * v);
    let (u, v, w) = (s(q.x - fx), s(q.y - fy), s(q.z - fz));
    let mut acc = 0.0;
    for (dz, wz) in [(0, 1.0 - w), (1, w)] {
        for (dy, wy) in [(0, 1.0 - v), (1, v)] {
            for (dx, wx) in [(0, 1.0 - u), (1, u)] {
                acc += wx * wy * wz * lattice(seed, ix + dx, iy + dy, iz + dz);
            }
        }
    }
    acc
}

fn scale3(c: [f64; 3], k: f64) -> [f64; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

fn jitter_colour(rng: &mut Pcg64, c: [f64; 3], amount: f64) -> [f64; 3] {
    let k = 1.0 + rng.random_range(-amount..=amount);
    c.map(|v| (v * k * (1.0 + rng.random_range(-0.3 * amount..=0.3 * amount))).clamp(0.0, 1.0))
}

fn pick<T: Copy>(rng: &mut Pcg64, items: &[T]) -> T {
    items[rng.random_range(0..items.len())]
}

fn draw(rng: &mut Pcg64, r: [f64; 2]) -> f64 {
    if r[1] > r[0] { rng.random_range(r[0]..r[1]) } else { r[0] }
}

const PLASTER: [[f64; 3]; 7] = [
    [0.75, 0.66, 0.48],
    [0.80, 0.76, 0.66],
    [0.62, 0.50, 0.38],
    [0.72, 0.52, 0.46],
    [0.50, 0.56, 0.62],
    [0.85, 0.84, 0.80],
    [0.55, 0.62, 0.45],
];
const BRICK: [[f64; 3]; 3] = [[0.36, 0.12, 0.07], [0.45, 0.21, 0.10], [0.28, 0.14, 0.10]];
const CONCRETE: [[f64; 3]; 2] = [[0.42, 0.42, 0.40], [0.30, 0.30, 0.31]];
const CAR_PAINT: [[f64; 3]; 8] = [
    [0.80, 0.80, 0.80],
    [0.03, 0.03, 0.03],
    [0.45, 0.46, 0.48],
    [0.55, 0.04, 0.03],
    [0.05, 0.12, 0.45],
    [0.15, 0.15, 0.16],
    [0.10, 0.25, 0.12],
    [0.60, 0.45, 0.10],
];
const SIGN: [[f64; 3]; 4] =
    [[0.60, 0.03, 0.03], [0.02, 0.10, 0.50], [0.80, 0.60, 0.00], [0.80, 0.80, 0.80]];
const FOLIAGE: [[f64; 3]; 4] =
    [[0.05, 0.15, 0.03], [0.08, 0.18, 0.04], [0.04, 0.11, 0.04], [0.18, 0.16, 0.03]];
/// Mirror fractions of window glass and car glass: enough to show the sky, little enough that
/// windows stay darker than walls, as they look by day.
const GLASS_SPECULAR: f64 = 0.2;
const CAR_GLASS_SPECULAR: f64 = 0.12;
const CAR_GLASS: [f64; 3] = [0.02, 0.02, 0.03];
const MORTAR: [f64; 3] = [0.45, 0.43, 0.40];
const METAL: [f64; 3] = [0.25, 0.25, 0.27];
const GLASS: [f64; 3] = [0.03, 0.04, 0.06];
const TIRE: [f64; 3] = [0.02, 0.02, 0.02];
const BARK: [f64; 3] = [0.12, 0.08, 0.05];
const ROOF: [f64; 3] = [0.10, 0.08, 0.08];
const MARKING: [f64; 3] = [0.75, 0.75, 0.72];
const DOOR: [[f64; 3]; 3] = [[0.20, 0.10, 0.05], [0.05, 0.05, 0.05], [0.06, 0.15, 0.10]];

/// Width of painted lane lines, metres.
const LINE_WIDTH: f64 = 0.15;
/// Dashed line: paint length and period, metres.
const DASH: f64 = 3.0;
const DASH_PERIOD: f64 = 9.0;
/// Free road ahead of and behind the vehicle's LiDAR (half a car plus a gap), metres.
const TRAFFIC_CLEARANCE: f64 = 6.0;
/// Curb stone width, metres.
const CURB_WIDTH: f64 = 0.2;

/// Occupied intervals along x, for placing things on a sidewalk or parking strip without overlap.
#[derive(Default)]
struct Slots(Vec<(f64, f64)>);

impl Slots {
    fn try_take(&mut self, lo: f64, hi: f64) -> bool {
        if self.0.iter().any(|&(a, b)| lo < b && a < hi) {
            return false;
        }
        self.0.push((lo, hi));
        true
    }
}

struct Builder {
    shapes: Vec<Shape>,
    primitives: Vec<(u32, Finish)>,
    objects: Vec<ObjectKind>,
}

impl Builder {
    fn object(&mut self, kind: ObjectKind) -> u32 {
        self.objects.push(kind);
        (self.objects.len() - 1) as u32
    }

    fn add(
        &mut self,
        id: u32,
        shape: Shape,
        material: Material,
        albedo: [f64; 3],
        pattern: Pattern,
    ) {
        self.shapes.push(shape);
        self.primitives.push((id, Finish { material, albedo, pattern }));
    }
}

fn aabb(x: [f64; 2], y: [f64; 2], z: [f64; 2]) -> Shape {
    Shape::Box {
        min: Point3::new(x[0].min(x[1]), y[0].min(y[1]), z[0].min(z[1])),
        max: Point3::new(x[0].max(x[1]), y[0].max(y[1]), z[0].max(z[1])),
    }
}

/// How many of something to place along `length` metres at `per_100m`: the integer part plus
/// one more with probability equal to the fraction.
fn how_many(rng: &mut Pcg64, per_100m: f64, length: f64) -> usize {
    let mean = per_100m * length / 100.0;
    let base = mean.floor();
    base as usize + usize::from(rng.random_bool((mean - base).clamp(0.0, 1.0)))
}

impl Scene {
    /// Lays out a street from `rng` (config validated by the caller), keeping traffic clear of
    /// the vehicle at scene position `ego` (x, y).
    pub fn generate(
        config: &SceneConfig,
        rng: &mut Pcg64,
        texture_seed: u64,
        sun_elevation_deg: [f64; 2],
        ego: [f64; 2],
    ) -> Self {
        let c = config;
        let half_len = 0.5 * c.street_length;
        let carriageway_half = 0.5 * c.lanes as f64 * c.lane_width;
        let road_half = carriageway_half + c.parking_width;
        let road = RoadLayout {
            lanes: c.lanes,
            lane_width: c.lane_width,
            carriageway_half,
            road_half,
            asphalt: jitter_colour(rng, [0.055, 0.055, 0.06], 0.25),
            terrain: if rng.random_bool(0.6) {
                jitter_colour(rng, [0.08, 0.14, 0.04], 0.2)
            } else {
                jitter_colour(rng, [0.20, 0.17, 0.12], 0.2)
            },
        };
        let mut b = Builder {
            shapes: Vec::new(),
            primitives: Vec::new(),
            objects: vec![ObjectKind::Sky, ObjectKind::Road, ObjectKind::Terrain],
        };
        // Cross streets, at least a block apart and inside the street.
        let mut crossings: Vec<Crossing> = Vec::new();
        let cross_sidewalk = draw(rng, c.sidewalk_width);
        for _ in 0..how_many(rng, c.cross_streets_per_100m, c.street_length) {
            let half_width = c.lane_width;
            let reach = half_width + cross_sidewalk;
            if half_len - reach <= 0.0 {
                break;
            }
            let x = rng.random_range(-(half_len - reach)..(half_len - reach));
            if crossings.iter().all(|k| (k.x - x).abs() > MIN_BLOCK + reach) {
                crossings.push(Crossing { x, half_width, half_width_with_sidewalks: reach });
            }
        }
        crossings.sort_by(|a, b| a.x.total_cmp(&b.x));
        // The main sidewalks run between the cross streets' carriageways.
        let mut segments = Vec::new();
        let mut start = -half_len;
        for k in &crossings {
            segments.push([start, k.x - k.half_width]);
            start = k.x + k.half_width;
        }
        segments.push([start, half_len]);
        for side in [1.0, -1.0] {
            let sidewalk_width = draw(rng, c.sidewalk_width).max(CURB_WIDTH + 0.5);
            let inner = road_half;
            let outer = road_half + sidewalk_width;
            // Sidewalk and curb: one object of two materials.
            let sidewalk = b.object(ObjectKind::Sidewalk);
            let paving = jitter_colour(rng, [0.33, 0.32, 0.30], 0.2);
            let tile = pick(rng, &[0.3, 0.5, 0.6]);
            for &x_span in &segments {
                b.add(
                    sidewalk,
                    aabb(x_span, [side * inner, side * (inner + CURB_WIDTH)], [0.0, c.curb_height]),
                    Material::Curb,
                    [0.5, 0.5, 0.48],
                    Pattern::Plain,
                );
                b.add(
                    sidewalk,
                    aabb(x_span, [side * (inner + CURB_WIDTH), side * outer], [0.0, c.curb_height]),
                    Material::Sidewalk,
                    paving,
                    Pattern::Tiles(tile),
                );
            }
            // Along each cross street: its sidewalks, and buildings beyond the corner lots.
            let far = road_half + CROSS_STREET_LENGTH;
            for k in &crossings {
                for dir in [-1.0, 1.0] {
                    let curb_x = k.x + dir * k.half_width;
                    let edge_x = k.x + dir * k.half_width_with_sidewalks;
                    b.add(
                        sidewalk,
                        aabb([curb_x, edge_x], [side * outer, side * far], [0.0, c.curb_height]),
                        Material::Sidewalk,
                        paving,
                        Pattern::Tiles(tile),
                    );
                    let mut y = outer + c.building_setback[1] + c.building_depth[1] + 1.0;
                    while y < far {
                        let width = draw(rng, c.building_width);
                        let front = edge_x + dir * draw(rng, c.building_setback);
                        let depth = draw(rng, c.building_depth);
                        let y1 = (y + width).min(far);
                        add_building(
                            &mut b,
                            rng,
                            c,
                            [front, front + dir * depth],
                            [side * y, side * y1],
                            [-dir, 0.0],
                        );
                        y = y1
                            + if rng.random_bool(c.building_gap_probability) {
                                rng.random_range(2.0..8.0)
                            } else {
                                0.0
                            };
                    }
                }
            }

            // Buildings, wall to wall with occasional alleys, from beyond one end to the other.
            let mut x = -half_len - draw(rng, [0.0, c.building_width[1]]);
            while x < half_len {
                let width = draw(rng, c.building_width);
                let setback = draw(rng, c.building_setback);
                let depth = draw(rng, c.building_depth);
                let front = outer + setback;
                // Stop short of a cross street and continue after it.
                if let Some(cross) = crossings.iter().find(|k| {
                    x + width > k.x - k.half_width_with_sidewalks
                        && x < k.x + k.half_width_with_sidewalks
                }) {
                    let end = cross.x - cross.half_width_with_sidewalks;
                    if end - x > 4.0 {
                        add_building(
                            &mut b,
                            rng,
                            c,
                            [x, end],
                            [side * front, side * (front + depth)],
                            [0.0, -side],
                        );
                    }
                    x = cross.x + cross.half_width_with_sidewalks + draw(rng, c.building_setback);
                    continue;
                }
                add_building(
                    &mut b,
                    rng,
                    c,
                    [x, x + width],
                    [side * front, side * (front + depth)],
                    [0.0, -side],
                );
                x += width;
                if rng.random_bool(c.building_gap_probability) {
                    x += rng.random_range(2.0..8.0);
                }
            }

            // Street furniture on the sidewalk, without overlaps.
            let keep_out = |margin: f64| {
                Slots(
                    crossings
                        .iter()
                        .map(|k| {
                            (
                                k.x - k.half_width_with_sidewalks - margin,
                                k.x + k.half_width_with_sidewalks + margin,
                            )
                        })
                        .collect(),
                )
            };
            let mut slots = keep_out(1.0);
            let place = |rng: &mut Pcg64, slots: &mut Slots, clearance: f64| -> Option<f64> {
                (0..20).find_map(|_| {
                    let x = rng.random_range(-half_len..half_len);
                    slots.try_take(x - clearance, x + clearance).then_some(x)
                })
            };
            let furniture_y = |offset: f64| side * (inner + (offset).min(sidewalk_width - 0.2));
            for _ in 0..how_many(rng, c.poles_per_100m, c.street_length) {
                let Some(x) = place(rng, &mut slots, 1.5) else { continue };
                let id = b.object(ObjectKind::StreetLight);
                let y = furniture_y(0.5);
                let h = rng.random_range(6.0..8.5);
                b.add(
                    id,
                    Shape::Cylinder {
                        axis: 2,
                        center: Point3::new(x, y, 0.0),
                        radius: 0.1,
                        lo: 0.0,
                        hi: h,
                    },
                    Material::Metal,
                    METAL,
                    Pattern::Plain,
                );
                let reach = rng.random_range(1.2..2.2);
                b.add(
                    id,
                    aabb([x - 0.05, x + 0.05], [y, y - side * reach], [h - 0.1, h]),
                    Material::Metal,
                    METAL,
                    Pattern::Plain,
                );
                let tip = y - side * reach;
                b.add(
                    id,
                    aabb([x - 0.3, x + 0.3], [tip - 0.15, tip + 0.15], [h - 0.25, h - 0.05]),
                    Material::Metal,
                    [0.4, 0.4, 0.38],
                    Pattern::Plain,
                );
            }
            for _ in 0..how_many(rng, c.signs_per_100m, c.street_length) {
                let Some(x) = place(rng, &mut slots, 0.6) else { continue };
                let id = b.object(ObjectKind::Sign);
                let y = furniture_y(0.4);
                let top = rng.random_range(2.5..3.2);
                b.add(
                    id,
                    Shape::Cylinder {
                        axis: 2,
                        center: Point3::new(x, y, 0.0),
                        radius: 0.035,
                        lo: 0.0,
                        hi: top,
                    },
                    Material::Metal,
                    METAL,
                    Pattern::Plain,
                );
                // The plate is mounted on the side of the pole facing the traffic of its side of
                // the road (driving on the right): towards −x on the right (−y) side, where
                // traffic heads +x, and towards +x on the left side.
                let face = side;
                let size = rng.random_range(0.5..0.8);
                let x0 = x + face * 0.04;
                b.add(
                    id,
                    aabb(
                        [x0, x0 + face * 0.03],
                        [y - size / 2.0, y + size / 2.0],
                        [top - size, top],
                    ),
                    Material::SignFace,
                    pick(rng, &SIGN),
                    Pattern::Plain,
                );
            }
            for _ in 0..how_many(rng, c.trees_per_100m, c.street_length) {
                let Some(x) = place(rng, &mut slots, 2.0) else { continue };
                let id = b.object(ObjectKind::Tree);
                let y = furniture_y(1.0);
                let trunk_h = rng.random_range(2.0..3.5);
                let rxy = rng.random_range(1.2..2.8);
                let rz = rng.random_range(1.5..3.5);
                let centre_z = trunk_h + 0.8 * rz;
                let trunk_r = rng.random_range(0.1..0.22);
                let bark = jitter_colour(rng, BARK, 0.2);
                b.add(
                    id,
                    Shape::Cylinder {
                        axis: 2,
                        center: Point3::new(x, y, 0.0),
                        radius: trunk_r,
                        lo: 0.0,
                        hi: centre_z,
                    },
                    Material::Bark,
                    bark,
                    Pattern::Plain,
                );
                let crown = Shape::Ellipsoid {
                    center: Point3::new(x, y, centre_z),
                    radii: Vector3::new(rxy * rng.random_range(0.85..1.15), rxy, rz),
                };
                let leaves = pick(rng, &FOLIAGE);
                let leaves = jitter_colour(rng, leaves, 0.15);
                b.add(id, crown, Material::Foliage, leaves, Pattern::Plain);
            }

            // Parked cars along the curb.
            let mut parked = keep_out(5.0);
            let lane_y = if c.parking_width > 0.0 {
                road_half - 0.5 * c.parking_width
            } else {
                road_half - 1.0
            };
            for _ in 0..how_many(rng, c.cars_per_100m, c.street_length) {
                let length = rng.random_range(3.8..4.9);
                let Some(x) = (0..20).find_map(|_| {
                    let x = rng.random_range(-half_len..half_len);
                    parked.try_take(x - 0.5 * length - 0.5, x + 0.5 * length + 0.5).then_some(x)
                }) else {
                    continue;
                };
                let yc = side * (lane_y + rng.random_range(-0.15..0.15));
                add_car(&mut b, rng, x, yc, length);
            }
        }
        // Traffic in the driving lanes, not overlapping each other or the vehicle.
        let mut lane_slots: Vec<Slots> = (0..c.lanes).map(|_| Slots::default()).collect();
        for _ in 0..how_many(rng, c.traffic_per_100m, c.street_length) {
            let lane = rng.random_range(0..c.lanes);
            let yc = -carriageway_half
                + (lane as f64 + 0.5) * c.lane_width
                + rng.random_range(-0.2..0.2);
            let length = rng.random_range(3.8..4.9);
            let x = rng.random_range(-half_len..half_len);
            let clear_of_ego = (x - ego[0]).abs() > 0.5 * length + TRAFFIC_CLEARANCE
                || (yc - ego[1]).abs() > 0.5 * c.lane_width + 1.0;
            if clear_of_ego
                && lane_slots[lane].try_take(x - 0.5 * length - 2.0, x + 0.5 * length + 2.0)
            {
                add_car(&mut b, rng, x, yc, length);
            }
        }
        let sun_azimuth = rng.random_range(0.0..std::f64::consts::TAU);
        let sun_elevation = draw(rng, sun_elevation_deg).to_radians();
        let sun = Vector3::new(
            sun_elevation.cos() * sun_azimuth.cos(),
            sun_elevation.cos() * sun_azimuth.sin(),
            sun_elevation.sin(),
        );
        let bvh = Bvh::build(&b.shapes);
        Self {
            crossings,
            shapes: b.shapes,
            primitives: b.primitives,
            objects: b.objects,
            road,
            sun,
            texture_seed,
            bvh,
        }
    }

    /// The nearest hit of `ray` with `t` in `(t_min, t_max)`, ground plane included.
    pub fn trace(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<SceneHit> {
        let mut t_max = t_max.min(GROUND_HORIZON);
        let mut best = None;
        if ray.dir.z < 0.0 && ray.origin.z > 0.0 {
            let t = -ray.origin.z / ray.dir.z;
            if t > t_min && t < t_max {
                let point = ray.at(t);
                let id = if self.on_road(point.x, point.y) { ROAD_ID } else { TERRAIN_ID };
                best = Some(SceneHit {
                    t,
                    point: Point3::new(point.x, point.y, 0.0),
                    normal: Vector3::z(),
                    object_id: id,
                    primitive: None,
                });
                t_max = t;
            }
        }
        if let Some(hit) = self.bvh.intersect(&self.shapes, ray, t_min, t_max) {
            let mut normal = hit.normal;
            if normal.dot(&ray.dir) > 0.0 {
                normal = -normal;
            }
            best = Some(SceneHit {
                t: hit.t,
                point: ray.at(hit.t),
                normal,
                object_id: self.primitives[hit.index].0,
                primitive: Some(hit.index),
            });
        }
        best
    }

    /// Whether anything blocks `ray` in `(t_min, t_max)`; the ground only shadows from below,
    /// which never happens for the sun, so only primitives are tested.
    pub fn occluded(&self, ray: &Ray, t_min: f64, t_max: f64) -> bool {
        self.bvh.occluded(&self.shapes, ray, t_min, t_max)
    }

    /// Material, albedo, specularity and reflectance at a hit; `noise` scales the texture, and
    /// `footprint` (metres a pixel covers there, 0 for the LiDAR) fades patterns finer than a
    /// pixel to their mean colour, so bricks and joints do not alias into moiré.
    pub fn surface(&self, hit: &SceneHit, noise: f64, footprint: f64) -> Surface {
        let p = &hit.point;
        let (material, albedo, specular) = match hit.primitive {
            None => self.ground_surface(p),
            Some(i) => {
                let finish = &self.primitives[i].1;
                match finish.pattern {
                    Pattern::Plain => {
                        let spec = match finish.material {
                            Material::CarPaint => 0.08,
                            Material::SignFace => 0.05,
                            _ => 0.0,
                        };
                        (finish.material, finish.albedo, spec)
                    }
                    Pattern::Tiles(size) => {
                        let near_joint = |v: f64| {
                            let f = (v / size).rem_euclid(1.0);
                            !(0.04..=0.96).contains(&f)
                        };
                        let seam = hit.normal.z > 0.5 && (near_joint(p.x) || near_joint(p.y));
                        // Joints cover 8 % of the area at 0.6 albedo: mean 0.968.
                        let fine = if seam { scale3(finish.albedo, 0.6) } else { finish.albedo };
                        let albedo =
                            fade(fine, scale3(finish.albedo, 0.968), footprint, 0.08 * size);
                        (finish.material, albedo, 0.0)
                    }
                    Pattern::Facade(f) => facade_surface(
                        &self.shapes[i],
                        &f,
                        finish.albedo,
                        p,
                        &hit.normal,
                        footprint,
                    ),
                    Pattern::Cabin => cabin_surface(&self.shapes[i], finish.albedo, p, &hit.normal),
                    Pattern::Van(sill) => {
                        van_surface(&self.shapes[i], finish.albedo, sill, p, &hit.normal)
                    }
                }
            }
        };
        let gain = noise * material.noise_gain();
        let albedo = if gain > 0.0 {
            let n = 0.6 * value_noise(self.texture_seed, p, 3.0)
                + 0.4 * value_noise(self.texture_seed ^ 1, p, 0.4);
            let k = (1.0 + gain * 2.0 * (n - 0.5)).max(0.0);
            albedo.map(|v| (v * k).clamp(0.0, 1.0))
        } else {
            albedo
        };
        Surface { material, albedo, specular, reflectance: material.reflectance() }
    }

    /// The cross street at `x`, if any.
    fn crossing_at(&self, x: f64) -> Option<&Crossing> {
        self.crossings.iter().find(|k| (x - k.x).abs() < k.half_width)
    }

    /// Whether ground point `(x, y)` is road (main street or a cross street).
    fn on_road(&self, x: f64, y: f64) -> bool {
        y.abs() < self.road.road_half
            || (y.abs() < self.road.road_half + CROSS_STREET_LENGTH
                && self.crossing_at(x).is_some())
    }

    fn ground_surface(&self, p: &Point3<f64>) -> (Material, [f64; 3], f64) {
        let r = &self.road;
        if !self.on_road(p.x, p.y) {
            return (Material::Terrain, r.terrain, 0.0);
        }
        let crossing = self.crossing_at(p.x);
        if p.y.abs() >= r.road_half {
            // A cross street: dashed centre line along y.
            let line = crossing.is_some_and(|k| (p.x - k.x).abs() < 0.5 * LINE_WIDTH)
                && p.y.rem_euclid(DASH_PERIOD) < DASH;
            return if line {
                (Material::LaneMarking, MARKING, 0.0)
            } else {
                (Material::Asphalt, r.asphalt, 0.0)
            };
        }
        let near = |y0: f64| (p.y - y0).abs() < 0.5 * LINE_WIDTH;
        // Solid edge lines between the driving lanes and the parking strips, open at junctions.
        let edge_inset = if r.road_half > r.carriageway_half { 0.0 } else { 0.3 };
        let edge = crossing.is_none()
            && (near(r.carriageway_half - edge_inset) || near(-(r.carriageway_half - edge_inset)));
        // Dashed lines between lanes.
        let dashed = (1..r.lanes).any(|k| near(-r.carriageway_half + k as f64 * r.lane_width))
            && p.x.rem_euclid(DASH_PERIOD) < DASH;
        if edge || dashed {
            (Material::LaneMarking, MARKING, 0.0)
        } else {
            (Material::Asphalt, r.asphalt, 0.0)
        }
    }
}

/// A building occupying `x × y` (either order) whose street is towards `street_normal`.
fn add_building(
    b: &mut Builder,
    rng: &mut Pcg64,
    c: &SceneConfig,
    x: [f64; 2],
    y: [f64; 2],
    street_normal: [f64; 2],
) {
    let floor_height = rng.random_range(2.9..3.6);
    let floors = (draw(rng, c.building_height) / floor_height).round().max(1.0);
    let height = floors * floor_height + rng.random_range(0.0..0.8);
    let (wall, albedo) = match rng.random_range(0..10) {
        0..=4 => (Material::Plaster, pick(rng, &PLASTER)),
        5..=7 => (Material::Brick, pick(rng, &BRICK)),
        _ => (Material::Concrete, pick(rng, &CONCRETE)),
    };
    let albedo = jitter_colour(rng, albedo, 0.12);
    let facade = Facade {
        wall,
        floor_height,
        bay_width: rng.random_range(2.2..4.0),
        window_fraction: rng.random_range(0.35..0.65),
        window_height: rng.random_range(1.2_f64..1.9).min(floor_height - 0.9),
        sill_height: rng.random_range(0.7..1.0),
        glass: jitter_colour(rng, GLASS, 0.3),
        door_at: rng.random_range(0.1..0.9),
        street_normal,
    };
    let id = b.object(ObjectKind::Building);
    b.add(id, aabb(x, y, [0.0, height]), wall, albedo, Pattern::Facade(facade));
}

fn add_car(b: &mut Builder, rng: &mut Pcg64, x: f64, yc: f64, length: f64) {
    let id = b.object(ObjectKind::Car);
    let paint = pick(rng, &CAR_PAINT);
    let paint = jitter_colour(rng, paint, 0.1);
    let width = rng.random_range(1.7..1.95);
    let clearance = 0.28;
    let van = rng.random_bool(0.15);
    let body_top =
        clearance + if van { rng.random_range(1.4..1.8) } else { rng.random_range(0.6..0.8) };
    let (x0, x1) = (x - 0.5 * length, x + 0.5 * length);
    let (y0, y1) = (yc - 0.5 * width, yc + 0.5 * width);
    let pattern =
        if van { Pattern::Van(body_top - rng.random_range(0.55..0.7)) } else { Pattern::Plain };
    b.add(id, aabb([x0, x1], [y0, y1], [clearance, body_top]), Material::CarPaint, paint, pattern);
    if !van {
        let cabin_len = length * rng.random_range(0.45..0.6);
        let shift = length * rng.random_range(-0.08..0.02);
        let cabin_h = rng.random_range(0.45..0.6);
        b.add(
            id,
            aabb(
                [x + shift - 0.5 * cabin_len, x + shift + 0.5 * cabin_len],
                [y0 + 0.06, y1 - 0.06],
                [body_top, body_top + cabin_h],
            ),
            Material::CarGlass,
            paint,
            Pattern::Cabin,
        );
    }
    let radius = rng.random_range(0.3..0.35);
    for wx in [x0 + 0.8, x1 - 0.8] {
        for (lo, hi) in [(y0 - 0.01, y0 + 0.22), (y1 - 0.22, y1 + 0.01)] {
            b.add(
                id,
                Shape::Cylinder { axis: 1, center: Point3::new(wx, 0.0, radius), radius, lo, hi },
                Material::Tire,
                TIRE,
                Pattern::Plain,
            );
        }
    }
}

/// Horizontal coordinate along a box face and the face length, for faces with horizontal normal.
fn face_coordinates(
    shape: &Shape,
    p: &Point3<f64>,
    normal: &Vector3<f64>,
) -> Option<(f64, f64, Point3<f64>)> {
    let Shape::Box { min, max } = shape else { return None };
    if normal.z.abs() > 0.5 {
        return None;
    }
    Some(if normal.y.abs() > 0.5 {
        (p.x - min.x, max.x - min.x, *min)
    } else {
        (p.y - min.y, max.y - min.y, *min)
    })
}

fn facade_surface(
    shape: &Shape,
    f: &Facade,
    wall: [f64; 3],
    p: &Point3<f64>,
    normal: &Vector3<f64>,
    footprint: f64,
) -> (Material, [f64; 3], f64) {
    let Some((u, len, min)) = face_coordinates(shape, p, normal) else {
        return (Material::Roof, ROOF, 0.0);
    };
    let v = p.z - min.z;
    let bays = (len / f.bay_width).round().max(1.0);
    let bay = len / bays;
    let bay_index = (u / bay).floor();
    let in_bay = u - bay_index * bay;
    let half_window = 0.5 * f.window_fraction * bay;
    let centred = (in_bay - 0.5 * bay).abs();
    let street_face = normal.x * f.street_normal[0] + normal.y * f.street_normal[1] > 0.5;
    // Door: ground floor of the street face, in the bay nearest `door_at`.
    let door_bay = (f.door_at * bays).floor();
    if street_face && bay_index == door_bay && v < 2.2 && centred < 0.6 {
        let c = DOOR[(door_bay as usize) % DOOR.len()];
        return (Material::Door, c, 0.0);
    }
    let floor = (v / f.floor_height).floor();
    let in_floor = v - floor * f.floor_height;
    let window = centred < half_window
        && in_floor > f.sill_height
        && in_floor < f.sill_height + f.window_height
        // No windows in a sliver of a floor under the roof line.
        && v + (f.floor_height - in_floor) <= shape_height(shape) + 1e-9;
    if window {
        // A light frame around the glass.
        let frame = half_window - centred < 0.06
            || in_floor - f.sill_height < 0.06
            || f.sill_height + f.window_height - in_floor < 0.06;
        if frame {
            return (f.wall, [0.7, 0.7, 0.68], 0.0);
        }
        return (Material::Glass, f.glass, GLASS_SPECULAR);
    }
    if f.wall == Material::Brick {
        // Mortar is ≈ 19 % of the wall (15 % of the rows, 5 % of the rest).
        let brick_mean = [0, 1, 2].map(|c| 0.81 * wall[c] + 0.19 * MORTAR[c]);
        // Running bond: 0.25 × 0.075 m bricks, each row offset by half a brick.
        let row = (v / 0.075).floor();
        let col = ((u + 0.125 * row.rem_euclid(2.0)) / 0.25).floor();
        let mortar = (v / 0.075).rem_euclid(1.0) < 0.15
            || ((u + 0.125 * row.rem_euclid(2.0)) / 0.25).rem_euclid(1.0) < 0.05;
        if mortar {
            return (Material::Brick, fade(MORTAR, brick_mean, footprint, 0.02), 0.0);
        }
        let k = 0.85 + 0.3 * lattice(0xB41C, row as i64, col as i64, 0);
        return (Material::Brick, fade(scale3(wall, k), brick_mean, footprint, 0.02), 0.0);
    }
    // A darker plinth and a band between floors.
    if v < 0.5 || (in_floor < 0.15 && floor > 0.0) {
        return (f.wall, scale3(wall, 0.75), 0.0);
    }
    (f.wall, wall, 0.0)
}

fn van_surface(
    shape: &Shape,
    paint: [f64; 3],
    sill: f64,
    p: &Point3<f64>,
    normal: &Vector3<f64>,
) -> (Material, [f64; 3], f64) {
    let (_, hi) = shape.bounds();
    match face_coordinates(shape, p, normal) {
        Some((u, len, _)) if p.z > sill && p.z < hi.z - 0.12 && u > 0.15 && len - u > 0.15 => {
            // Side windows split by pillars every ~1.2 m.
            let pillar = normal.y.abs() > 0.5 && ((u / 1.2).rem_euclid(1.0) < 0.06);
            if pillar {
                (Material::CarPaint, paint, 0.08)
            } else {
                (Material::CarGlass, CAR_GLASS, CAR_GLASS_SPECULAR)
            }
        }
        _ => (Material::CarPaint, paint, 0.08),
    }
}

/// `fine` where a pixel resolves detail of size `detail`, blending to `mean` as the pixel's
/// footprint grows to twice that.
fn fade(fine: [f64; 3], mean: [f64; 3], footprint: f64, detail: f64) -> [f64; 3] {
    let w = ((footprint - 0.5 * detail) / (1.5 * detail)).clamp(0.0, 1.0);
    [0, 1, 2].map(|c| fine[c] + (mean[c] - fine[c]) * w)
}

fn shape_height(shape: &Shape) -> f64 {
    let (lo, hi) = shape.bounds();
    hi.z - lo.z
}

fn cabin_surface(
    shape: &Shape,
    paint: [f64; 3],
    p: &Point3<f64>,
    normal: &Vector3<f64>,
) -> (Material, [f64; 3], f64) {
    let Some((u, len, min)) = face_coordinates(shape, p, normal) else {
        return (Material::CarPaint, paint, 0.08);
    };
    let v = p.z - min.z;
    let h = shape_height(shape);
    // Pillars at the ends and the middle of the side windows, and a painted rim under the roof.
    let pillar = u < 0.1 || len - u < 0.1 || (normal.y.abs() > 0.5 && (u - 0.5 * len).abs() < 0.05);
    if pillar || h - v < 0.06 {
        (Material::CarPaint, paint, 0.08)
    } else {
        (Material::CarGlass, CAR_GLASS, CAR_GLASS_SPECULAR)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(seed: u64) -> Scene {
        let config = SceneConfig::default();
        Scene::generate(&config, &mut stream_rng(seed, 1), seed, [30.0, 60.0], [0.0, -1.75])
    }

    #[test]
    fn layout_is_a_street() {
        let config = SceneConfig::default();
        let s = scene(3);
        let count = |k: ObjectKind| s.objects.iter().filter(|&&o| o == k).count();
        assert_eq!(count(ObjectKind::Sidewalk), 2);
        // Buildings line both sides of 260 m at ≤ 24 m (+ gaps) each.
        assert!(count(ObjectKind::Building) >= 2 * 260 / 32, "{}", count(ObjectKind::Building));
        assert!(count(ObjectKind::Car) >= 10 && count(ObjectKind::Tree) >= 5, "{:?}", s.objects);
        assert!(count(ObjectKind::StreetLight) >= 2 && count(ObjectKind::Sign) >= 1);
        // Every primitive has a valid object id; nothing stands on the driving lanes.
        for (shape, (id, _)) in s.shapes.iter().zip(&s.primitives) {
            assert!((*id as usize) < s.objects.len() && *id > TERRAIN_ID);
            let (lo, hi) = shape.bounds();
            assert!(lo.z >= -1e-12 && hi.z < 40.0);
            // Only traffic stands on the driving lanes, and never on the vehicle.
            let on_lanes = lo.y < s.road.carriageway_half - 0.01
                && hi.y > -s.road.carriageway_half + 0.01
                && lo.z < 2.0;
            let kind = s.objects[*id as usize];
            assert!(!on_lanes || kind == ObjectKind::Car, "{kind:?} {shape:?}");
            assert!(
                !(lo.x < 2.0 && hi.x > -2.0 && lo.y < -1.75 && hi.y > -1.75 && lo.z < 2.0),
                "{shape:?} on the vehicle"
            );
        }
        assert!(
            (s.road.road_half
                - (config.lanes as f64 * config.lane_width / 2.0 + config.parking_width))
                .abs()
                < 1e-12
        );
        assert!((s.sun.norm() - 1.0).abs() < 1e-12 && s.sun.z > 0.4);
    }

    #[test]
    fn surfaces_follow_the_geometry() {
        let s = scene(5);
        let down = |x: f64, y: f64| {
            let ray = Ray::new(Point3::new(x, y, 50.0), -Vector3::z());
            let hit = s.trace(&ray, 0.0, 100.0).unwrap();
            (hit, s.surface(&hit, 0.0, 0.0))
        };
        // Lane markings: the dashed centre line (2 lanes), on a dash and between dashes. Nothing
        // overhangs the centre line (crowns and lamp arms stop ≥ 4 m from it).
        let (hit, surf) = down(1.0, 0.0);
        assert_eq!(
            (hit.primitive, hit.object_id, surf.material),
            (None, ROAD_ID, Material::LaneMarking)
        );
        let (hit, surf) = down(5.0, 0.0);
        assert_eq!(
            (hit.primitive, hit.object_id, surf.material),
            (None, ROAD_ID, Material::Asphalt)
        );
        // The sidewalk is raised by the curb (except where a crown or car overhangs it).
        let curb_hits = (-50..50)
            .filter(|&x| {
                let (hit, surf) = down(f64::from(x), s.road.road_half + 0.1);
                surf.material == Material::Curb
                    && (hit.point.z - SceneConfig::default().curb_height).abs() < 1e-9
                    && s.objects[hit.object_id as usize] == ObjectKind::Sidewalk
            })
            .count();
        assert!(curb_hits >= 70, "{curb_hits}");
        // Paint reflects the LiDAR much more than asphalt.
        assert!(Material::LaneMarking.reflectance() > 4.0 * Material::Asphalt.reflectance());
        let noisy = s.surface(&hit, 1.0, 0.1);
        assert!(noisy.albedo.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn noise_is_deterministic_and_bounded() {
        let p = Point3::new(1.3, -7.2, 0.4);
        assert_eq!(value_noise(9, &p, 3.0), value_noise(9, &p, 3.0));
        assert_ne!(value_noise(9, &p, 3.0), value_noise(10, &p, 3.0));
        let mut lo: f64 = 1.0;
        let mut hi: f64 = 0.0;
        for i in 0..1000 {
            let v = value_noise(1, &Point3::new(i as f64 * 0.37, i as f64 * -0.11, 0.0), 1.0);
            lo = lo.min(v);
            hi = hi.max(v);
        }
        assert!(lo >= 0.0 && hi <= 1.0 && hi - lo > 0.5, "{lo} {hi}");
    }
}

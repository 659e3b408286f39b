//! The house model shared by the generator, the ProcTHOR loader, navigation and rendering.

use std::fmt;

use ddn_dataset::ObjectType;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::geometry::{
    Obb, P2, point_in_polygon, point_segment_distance, polygon_area, segments_intersect,
};
use crate::limits::{
    self, MAX_ANGLE_DEG, MAX_EXTENT_M, MAX_HEIGHT_M, MAX_OBJECT_SIZE_M, MAX_OBJECTS,
    MAX_POLYGON_POINTS, MAX_ROOMS, MAX_WALLS,
};

/// Agent capsule radius in metres (AI2-THOR's default agent).
pub const AGENT_RADIUS_M: f32 = 0.2;
/// Agent capsule height in metres.
pub const AGENT_HEIGHT_M: f32 = 1.8;

/// The four ProcTHOR room types.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum RoomType {
    /// Kitchen.
    Kitchen,
    /// Living room.
    LivingRoom,
    /// Bedroom.
    Bedroom,
    /// Bathroom.
    Bathroom,
}

impl RoomType {
    /// All four, in table order.
    pub const ALL: [RoomType; 4] = [
        RoomType::Kitchen,
        RoomType::LivingRoom,
        RoomType::Bedroom,
        RoomType::Bathroom,
    ];

    /// Index into per-room tables.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// ProcTHOR's spelling (`roomType`).
    pub const fn name(self) -> &'static str {
        match self {
            RoomType::Kitchen => "Kitchen",
            RoomType::LivingRoom => "LivingRoom",
            RoomType::Bedroom => "Bedroom",
            RoomType::Bathroom => "Bathroom",
        }
    }

    /// Parses ProcTHOR's spelling.
    pub fn parse(s: &str) -> Option<RoomType> {
        RoomType::ALL.into_iter().find(|r| r.name() == s)
    }
}

impl fmt::Display for RoomType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A room: a simple floor polygon on the x–z plane.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Room {
    /// The room's id (`room|3` or the generator's index).
    pub id: String,
    /// Its type.
    pub room_type: RoomType,
    /// Floor outline, in metres.
    pub polygon: Vec<P2>,
}

/// What an opening in a wall is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum HoleKind {
    /// A door or doorway: open from the floor up.
    Door,
    /// A window: open between a sill and a lintel.
    Window,
}

/// An opening in a wall, in the wall's own coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hole {
    /// Start along the wall, metres from its first end.
    pub t0: f32,
    /// End along the wall.
    pub t1: f32,
    /// Bottom of the opening above the floor.
    pub y0: f32,
    /// Top of the opening.
    pub y1: f32,
    /// Door or window.
    pub kind: HoleKind,
}

/// A straight wall from `a` to `b` (zero thickness, as ProcTHOR's wall polygons are), with
/// its openings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Wall {
    /// The wall's id.
    pub id: String,
    /// One end.
    pub a: P2,
    /// The other end.
    pub b: P2,
    /// Height in metres.
    pub height: f32,
    /// Openings, sorted by `t0`.
    pub holes: Vec<Hole>,
}

impl Wall {
    /// Length in metres.
    pub fn length(&self) -> f32 {
        ((self.b[0] - self.a[0]).powi(2) + (self.b[1] - self.a[1]).powi(2)).sqrt()
    }

    /// The point at distance `t` from `a`.
    pub fn at(&self, t: f32) -> P2 {
        let l = self.length().max(1e-6);
        let u = t / l;
        [
            self.a[0] + u * (self.b[0] - self.a[0]),
            self.a[1] + u * (self.b[1] - self.a[1]),
        ]
    }

    /// The parts of the wall that block an agent of height [`AGENT_HEIGHT_M`]: the wall
    /// minus its door openings (a window's sill blocks).
    pub fn blocking_segments(&self) -> Vec<(P2, P2)> {
        let mut out = Vec::new();
        let mut t = 0.0f32;
        let l = self.length();
        for h in self
            .holes
            .iter()
            .filter(|h| h.kind == HoleKind::Door && h.y0 <= 0.05)
        {
            if h.t0 > t {
                out.push((self.at(t), self.at(h.t0)));
            }
            t = t.max(h.t1);
        }
        if t < l {
            out.push((self.at(t), self.at(l)));
        }
        out
    }
}

/// How an object is placed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Support {
    /// Stands on the floor.
    Floor,
    /// Hangs on a wall.
    Wall,
    /// Stands on (or in) another object.
    On,
    /// A part of the building: a door frame or a window, in a wall opening.
    Structure,
}

/// An object in a house.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Object {
    /// The object's id (`Mug|surface|6|33`, as ProcTHOR names them).
    pub id: String,
    /// Its type.
    pub object_type: ObjectType,
    /// ProcTHOR asset id, when known.
    pub asset_id: Option<String>,
    /// Centre of its bounding box, metres (x, y, z).
    pub center: [f32; 3],
    /// Full extents of its bounding box at yaw 0 (x, y, z).
    pub size: [f32; 3],
    /// Rotation about +y in degrees.
    pub yaw_deg: f32,
    /// Index of the room it is in.
    pub room: Option<usize>,
    /// Index of the object it stands on.
    pub parent: Option<usize>,
    /// How it is placed.
    pub support: Support,
}

impl Object {
    /// Its footprint on the floor.
    pub fn footprint(&self) -> Obb {
        Obb {
            center: [self.center[0], self.center[2]],
            half: [self.size[0] / 2.0, self.size[2] / 2.0],
            yaw_deg: self.yaw_deg,
        }
    }

    /// Bottom and top heights.
    pub fn y_range(&self) -> (f32, f32) {
        (
            self.center[1] - self.size[1] / 2.0,
            self.center[1] + self.size[1] / 2.0,
        )
    }

    /// Whether the object blocks the agent: its height range overlaps the capsule's and it
    /// is not a wall opening (door frames and windows sit inside walls, whose blocking parts
    /// are the walls').
    pub fn blocks(&self) -> bool {
        let (y0, y1) = self.y_range();
        self.support != Support::Structure && y0 < AGENT_HEIGHT_M && y1 > 0.0
    }

    /// Planar (x, z) position of its centre.
    pub fn planar(&self) -> P2 {
        [self.center[0], self.center[2]]
    }
}

/// A house: rooms, walls with openings, objects.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct House {
    /// A name for messages: `procthor-gen:SEED` or the file it was loaded from.
    pub name: String,
    /// Rooms.
    pub rooms: Vec<Room>,
    /// Walls (each boundary once).
    pub walls: Vec<Wall>,
    /// Objects.
    pub objects: Vec<Object>,
    /// Ceiling height in metres.
    pub ceiling_m: f32,
}

impl House {
    /// Checks the geometric rules: at least one room; every count and number within
    /// [`crate::limits`] ([`House::check_limits`]); every floor polygon has ≥ 3 distinct
    /// points, is a simple closed ring (no edge crossing a non-adjacent one) with non-zero
    /// area; every object's centre lies in some room (wall objects within 0.3 m of one).
    /// Reachability is checked by the navigation grid.
    pub fn validate(&self) -> Result<()> {
        let err = |element: String, message: String| SimError::InvalidHouse {
            origin: self.name.clone(),
            element,
            message,
        };
        if self.rooms.is_empty() {
            return Err(err(
                "rooms".into(),
                "the house has no rooms; a house needs at least one room with a floorPolygon"
                    .into(),
            ));
        }
        self.check_limits()?;
        for (i, r) in self.rooms.iter().enumerate() {
            validate_polygon(&r.polygon)
                .map_err(|m| err(format!("rooms[{i}] ({}).floorPolygon", r.id), m))?;
        }
        for (i, o) in self.objects.iter().enumerate() {
            let p = o.planar();
            let inside = self.rooms.iter().any(|r| point_in_polygon(p, &r.polygon));
            let near = || {
                self.rooms.iter().any(|r| {
                    let n = r.polygon.len();
                    (0..n).any(|k| {
                        point_segment_distance(p, r.polygon[k], r.polygon[(k + 1) % n]) <= 0.3
                    })
                })
            };
            if !inside && !near() {
                return Err(err(
                    format!("objects[{i}] ({})", o.id),
                    format!(
                        "its centre (x {:.2}, z {:.2}) is outside every room",
                        p[0], p[1]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Checks every count and number against [`crate::limits`], in time linear in the
    /// house: counts of rooms, polygon points, walls, openings and objects; every coordinate
    /// finite and within ±1,000 m; the bounding box of floors and walls at most 64 m per
    /// side; wall and ceiling heights, openings, object sizes and angles in range. The error
    /// names the house, the element, the value and the valid range.
    ///
    /// [`House::validate`] runs it first; [`NavGrid`](crate::NavGrid) and
    /// [`Scene`](crate::Scene) run it before they allocate anything sized by the house.
    pub fn check_limits(&self) -> Result<()> {
        let err = |element: String, message: String| SimError::InvalidHouse {
            origin: self.name.clone(),
            element,
            message,
        };
        let holes: usize = self.walls.iter().map(|w| w.holes.len()).sum();
        for (n, max, what) in [
            (self.rooms.len(), MAX_ROOMS, "rooms"),
            (self.walls.len(), MAX_WALLS, "walls"),
            (holes, MAX_OBJECTS, "openings in walls"),
            (self.objects.len(), MAX_OBJECTS, "objects"),
        ] {
            limits::count(n, max, what).map_err(|m| err(what.into(), m))?;
        }
        // Bounding box of floors and walls, with the element at each end, for the message.
        let mut lo = [
            (f32::INFINITY, String::new()),
            (f32::INFINITY, String::new()),
        ];
        let mut hi = [
            (f32::NEG_INFINITY, String::new()),
            (f32::NEG_INFINITY, String::new()),
        ];
        let mut extend = |p: P2, element: &dyn Fn() -> String| {
            for k in 0..2 {
                if p[k] < lo[k].0 {
                    lo[k] = (p[k], element());
                }
                if p[k] > hi[k].0 {
                    hi[k] = (p[k], element());
                }
            }
        };
        for (i, r) in self.rooms.iter().enumerate() {
            let element = || format!("rooms[{i}] ({}).floorPolygon", r.id);
            limits::count(r.polygon.len(), MAX_POLYGON_POINTS, "points")
                .map_err(|m| err(element(), m))?;
            for (k, p) in r.polygon.iter().enumerate() {
                for (axis, v) in ["x", "z"].into_iter().zip(p) {
                    limits::coord(*v).map_err(|m| err(format!("{}[{k}].{axis}", element()), m))?;
                }
                extend(*p, &element);
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            let element = || format!("walls[{i}] ({})", w.id);
            for (end, p) in [("a", w.a), ("b", w.b)] {
                for (axis, v) in ["x", "z"].into_iter().zip(p) {
                    limits::coord(v).map_err(|m| err(format!("{}.{end}.{axis}", element()), m))?;
                }
                extend(p, &element);
            }
            limits::in_range(w.height, 0.0, MAX_HEIGHT_M, "m")
                .map_err(|m| err(format!("{}.height", element()), m))?;
            let len = w.length();
            for (k, h) in w.holes.iter().enumerate() {
                let at = |field: &str| format!("{}.holes[{k}].{field}", element());
                for (field, v) in [("t0", h.t0), ("t1", h.t1)] {
                    limits::in_range(v, 0.0, len, "m").map_err(|m| err(at(field), m))?;
                }
                for (field, v) in [("y0", h.y0), ("y1", h.y1)] {
                    limits::in_range(v, -MAX_HEIGHT_M, MAX_HEIGHT_M, "m")
                        .map_err(|m| err(at(field), m))?;
                }
            }
        }
        limits::in_range(self.ceiling_m, 0.0, MAX_HEIGHT_M, "m")
            .map_err(|m| err("ceiling".into(), m))?;
        for k in 0..2 {
            let ((a, from), (b, to)) = (&lo[k], &hi[k]);
            if b - a > MAX_EXTENT_M {
                let axis = ["x", "z"][k];
                return Err(err(
                    "extent".into(),
                    format!(
                        "floors and walls span {axis} from {} m ({from}) to {} m ({to}), {} m; \
                         a house may span at most {MAX_EXTENT_M} m on each axis",
                        limits::number(*a),
                        limits::number(*b),
                        limits::number(b - a),
                    ),
                ));
            }
        }
        for (i, o) in self.objects.iter().enumerate() {
            let element = |field: &str| format!("objects[{i}] ({}).{field}", o.id);
            for (axis, v) in ["x", "y", "z"].into_iter().zip(o.center) {
                limits::coord(v).map_err(|m| err(element(&format!("center.{axis}")), m))?;
            }
            for (axis, v) in ["x", "y", "z"].into_iter().zip(o.size) {
                limits::in_range(v, 0.0, MAX_OBJECT_SIZE_M, "m")
                    .map_err(|m| err(element(&format!("size.{axis}")), m))?;
            }
            limits::in_range(o.yaw_deg, -MAX_ANGLE_DEG, MAX_ANGLE_DEG, "degrees")
                .map_err(|m| err(element("yaw"), m))?;
            for (field, v) in [("room", o.room), ("parent", o.parent)] {
                let n = if field == "room" {
                    self.rooms.len()
                } else {
                    self.objects.len()
                };
                if let Some(v) = v.filter(|v| *v >= n) {
                    return Err(err(
                        element(field),
                        format!("index {v} is out of range: the house has {n}"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The index of the room containing planar point `p`.
    pub fn room_at(&self, p: P2) -> Option<usize> {
        self.rooms
            .iter()
            .position(|r| point_in_polygon(p, &r.polygon))
    }

    /// Bounds of all floors: (min x, min z, max x, max z).
    pub fn bounds(&self) -> [f32; 4] {
        let mut b = [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        ];
        for p in self.rooms.iter().flat_map(|r| &r.polygon) {
            b[0] = b[0].min(p[0]);
            b[1] = b[1].min(p[1]);
            b[2] = b[2].max(p[0]);
            b[3] = b[3].max(p[1]);
        }
        b
    }

    /// Distinct object types present.
    pub fn object_types(&self) -> Vec<ObjectType> {
        let mut v: Vec<ObjectType> = self.objects.iter().map(|o| o.object_type).collect();
        v.sort();
        v.dedup();
        v
    }
}

/// Checks that `poly` is a usable floor polygon; the message says what is wrong.
pub fn validate_polygon(poly: &[P2]) -> std::result::Result<(), String> {
    let mut pts: Vec<P2> = poly.to_vec();
    if pts.len() >= 2 && pts.first() == pts.last() {
        pts.pop(); // explicitly closed ring
    }
    if pts.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) {
        return Err("coordinates must be finite numbers".into());
    }
    pts.dedup();
    if pts.len() < 3 {
        return Err(format!(
            "has {} distinct points; a polygon needs at least 3",
            pts.len()
        ));
    }
    let n = pts.len();
    for i in 0..n {
        for j in i + 1..n {
            let adjacent = j == i + 1 || (i == 0 && j == n - 1);
            if !adjacent && segments_intersect(pts[i], pts[(i + 1) % n], pts[j], pts[(j + 1) % n]) {
                return Err(format!(
                    "is not a simple closed ring: edge {i} crosses edge {j}"
                ));
            }
        }
    }
    if polygon_area(&pts).abs() < 1e-4 {
        return Err("has zero area".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygon_rules() {
        let sq = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        assert!(validate_polygon(&sq).is_ok());
        let closed = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]];
        assert!(validate_polygon(&closed).is_ok());
        assert!(
            validate_polygon(&sq[..2])
                .unwrap_err()
                .contains("at least 3")
        );
        let bow = [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]];
        assert!(validate_polygon(&bow).unwrap_err().contains("crosses"));
        let flat = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]];
        assert!(validate_polygon(&flat).is_err());
    }

    #[test]
    fn doors_cut_blocking_segments() {
        let w = Wall {
            id: "w".into(),
            a: [0.0, 0.0],
            b: [4.0, 0.0],
            height: 2.5,
            holes: vec![
                Hole {
                    t0: 1.0,
                    t1: 2.0,
                    y0: 0.0,
                    y1: 2.1,
                    kind: HoleKind::Door,
                },
                Hole {
                    t0: 2.5,
                    t1: 3.5,
                    y0: 0.9,
                    y1: 2.0,
                    kind: HoleKind::Window,
                },
            ],
        };
        let segs = w.blocking_segments();
        assert_eq!(
            segs,
            vec![([0.0, 0.0], [1.0, 0.0]), ([2.0, 0.0], [4.0, 0.0])]
        );
    }
}

//! A loader for ProcTHOR house JSON, the format AI2-THOR's `Controller(scene=house)` takes:
//! rooms with `floorPolygon` and `roomType`; walls with their `polygon` (and `empty` for
//! open-plan boundaries); doors and windows that cut openings into the walls they name;
//! objects with `assetId`, `position` (the centre of the bounding box), `rotation` and nested
//! `children` in world coordinates.
//!
//! Two schemas ([`SCHEMAS`]): 1.0.0 (ProcTHOR's current houses: openings as `holePolygon`
//! with `assetPosition`, object ids `Type|room|n`) and 0.0.1 (the first ProcTHOR-10K release:
//! openings as `boundingBox {min, max}` with `assetOffset`, object ids of room numbers only,
//! so every type comes from the asset database). A file is read by its fields, whatever its
//! `metadata.schema` says; an opening with neither form is an error naming both.
//!
//! Datasets of many houses (ProcTHOR-10K's `train.jsonl.gz`, `val`, `test`: one house per
//! line, gzip-compressed or not) are read by index with [`load_house_lines`], streaming, so
//! a 10,000-house file is never held in memory.
//!
//! Geometry comes from the asset extents compiled into [`crate::tables`]: an unknown `assetId`
//! falls back to the median extents of its type, with a warning. An object whose type is not
//! one of DDN's 109 is skipped, with a warning.

use std::collections::{BTreeSet, HashMap};
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use ddn_dataset::ObjectType;
use serde::Deserialize;

use crate::action::Pose;
use crate::error::{Result, SimError};
use crate::house::{
    Hole, HoleKind, House, Object, Room, RoomType, Support, Wall, validate_polygon,
};
use crate::limits::{
    self, MAX_ANGLE_DEG, MAX_HOUSE_FILE_BYTES, MAX_OBJECTS, MAX_POLYGON_POINTS, MAX_ROOMS,
    MAX_WALLS,
};
use crate::tables::Tables;

#[derive(Deserialize)]
struct Xyz {
    #[serde(default)]
    x: f32,
    #[serde(default)]
    y: f32,
    #[serde(default)]
    z: f32,
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct JRoom {
    id: String,
    room_type: String,
    floor_polygon: Vec<Xyz>,
}

#[derive(Deserialize)]
struct JWall {
    id: String,
    polygon: Vec<Xyz>,
    #[serde(default)]
    empty: bool,
}

#[derive(Deserialize)]
struct JBox {
    min: Xyz,
    max: Xyz,
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct JHole {
    id: String,
    #[serde(default)]
    asset_id: Option<String>,
    wall0: String,
    #[serde(default)]
    wall1: Option<String>,
    /// Schema 1.0.0: the opening's two corners in wall coordinates.
    #[serde(default)]
    hole_polygon: Option<Vec<Xyz>>,
    /// Schema 1.0.0: the asset's centre in wall coordinates.
    #[serde(default)]
    asset_position: Option<Xyz>,
    /// Schema 0.0.1: the opening as a box in wall coordinates.
    #[serde(default)]
    bounding_box: Option<JBox>,
    /// Schema 0.0.1: the asset's offset in wall coordinates.
    #[serde(default)]
    asset_offset: Option<Xyz>,
}

impl JHole {
    /// The opening's corners in wall coordinates, whichever schema names them.
    fn corners(&self) -> Option<Vec<&Xyz>> {
        match (&self.hole_polygon, &self.bounding_box) {
            (Some(p), _) => Some(p.iter().collect()),
            (None, Some(b)) => Some(vec![&b.min, &b.max]),
            (None, None) => None,
        }
    }
}

/// An object's rotation: `{x, y, z}` degrees (ProcTHOR), or `{axis, degrees}` (AI2-THOR's
/// older procedural houses).
#[derive(Deserialize)]
#[serde(untagged)]
enum JRotation {
    Euler(Xyz),
    AxisAngle { axis: Xyz, degrees: f32 },
}

impl JRotation {
    /// The rotation about the vertical axis, degrees, and the three angles for the limits.
    fn yaw_deg(&self) -> f32 {
        match self {
            JRotation::Euler(r) => r.y,
            JRotation::AxisAngle { axis, degrees } => {
                if axis.y < 0.0 {
                    -degrees
                } else {
                    *degrees
                }
            }
        }
    }

    fn angles(&self) -> Xyz {
        match self {
            JRotation::Euler(r) => Xyz {
                x: r.x,
                y: r.y,
                z: r.z,
            },
            JRotation::AxisAngle { degrees, .. } => Xyz {
                x: 0.0,
                y: *degrees,
                z: 0.0,
            },
        }
    }
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct JObject {
    id: String,
    #[serde(default)]
    asset_id: Option<String>,
    position: Xyz,
    #[serde(default)]
    rotation: Option<JRotation>,
    #[serde(default)]
    children: Vec<JObject>,
}

#[derive(Deserialize)]
struct JAgent {
    #[serde(default)]
    horizon: f32,
    position: Xyz,
    #[serde(default)]
    rotation: Option<Xyz>,
}

#[derive(Deserialize, Default)]
struct JMeta {
    #[serde(default)]
    schema: Option<String>,
    #[serde(default)]
    agent: Option<JAgent>,
}

#[derive(Deserialize)]
struct JHouse {
    #[serde(default)]
    metadata: Option<JMeta>,
    rooms: Vec<JRoom>,
    #[serde(default)]
    walls: Vec<JWall>,
    #[serde(default)]
    doors: Vec<JHole>,
    #[serde(default)]
    windows: Vec<JHole>,
    #[serde(default)]
    objects: Vec<JObject>,
}

/// An element of the file and what is wrong with it.
type Violation = (String, String);

/// Checks the counts and numbers of the file against [`crate::limits`] before anything is
/// built from them: the loader's own work (matching doors to walls) is quadratic in the
/// counts, and an infinite coordinate (`1e39` reads as an infinite `f32`) would poison the
/// geometry. [`House::check_limits`] checks the built house again, whatever made it.
fn check_limits(j: &JHouse) -> std::result::Result<(), Violation> {
    fn objects(list: &[JObject]) -> usize {
        list.iter().map(|o| 1 + objects(&o.children)).sum()
    }
    let total = j.doors.len() + j.windows.len() + objects(&j.objects);
    for (n, max, what) in [
        (j.rooms.len(), MAX_ROOMS, "rooms"),
        (j.walls.len(), MAX_WALLS, "walls"),
        (total, MAX_OBJECTS, "objects"),
    ] {
        let message = |m: String| match what {
            "objects" => format!("{m} (doors, windows and objects with their children)"),
            _ => m,
        };
        limits::count(n, max, what).map_err(|m| (what.to_owned(), message(m)))?;
    }
    let points = |list: &[Xyz], element: &dyn Fn() -> String| {
        limits::count(list.len(), MAX_POLYGON_POINTS, "points").map_err(|m| (element(), m))?;
        list.iter()
            .enumerate()
            .try_for_each(|(k, p)| coords(p, &|| format!("{}[{k}]", element())))
    };
    for (i, r) in j.rooms.iter().enumerate() {
        points(&r.floor_polygon, &|| {
            format!("rooms[{i}] ({}).floorPolygon", r.id)
        })?;
    }
    for (i, w) in j.walls.iter().enumerate() {
        points(&w.polygon, &|| format!("walls[{i}] ({}).polygon", w.id))?;
    }
    for (list, name) in [(&j.doors, "doors"), (&j.windows, "windows")] {
        for (i, d) in list.iter().enumerate() {
            let element = || format!("{name}[{i}] ({})", d.id);
            if let Some(p) = &d.hole_polygon {
                points(p, &|| format!("{}.holePolygon", element()))?;
            }
            if let Some(b) = &d.bounding_box {
                coords(&b.min, &|| format!("{}.boundingBox.min", element()))?;
                coords(&b.max, &|| format!("{}.boundingBox.max", element()))?;
            }
            for (p, field) in [
                (&d.asset_position, "assetPosition"),
                (&d.asset_offset, "assetOffset"),
            ] {
                if let Some(p) = p {
                    coords(p, &|| format!("{}.{field}", element()))?;
                }
            }
        }
    }
    fn object(o: &JObject, path: &str) -> std::result::Result<(), Violation> {
        let element = || format!("{path} ({})", o.id);
        coords(&o.position, &|| format!("{}.position", element()))?;
        if let Some(r) = &o.rotation {
            angles(&r.angles(), &|| format!("{}.rotation", element()))?;
        }
        o.children
            .iter()
            .enumerate()
            .try_for_each(|(k, c)| object(c, &format!("{path}.children[{k}]")))
    }
    for (i, o) in j.objects.iter().enumerate() {
        object(o, &format!("objects[{i}]"))?;
    }
    if let Some(a) = j.metadata.as_ref().and_then(|m| m.agent.as_ref()) {
        coords(&a.position, &|| "metadata.agent.position".into())?;
        if let Some(r) = &a.rotation {
            angles(r, &|| "metadata.agent.rotation".into())?;
        }
        limits::in_range(a.horizon, -MAX_ANGLE_DEG, MAX_ANGLE_DEG, "degrees")
            .map_err(|m| ("metadata.agent.horizon".to_owned(), m))?;
    }
    Ok(())
}

/// Each of x, y, z a coordinate within ±[`limits::MAX_COORD_M`].
fn coords(p: &Xyz, element: &dyn Fn() -> String) -> std::result::Result<(), Violation> {
    [("x", p.x), ("y", p.y), ("z", p.z)]
        .into_iter()
        .try_for_each(|(axis, v)| {
            limits::coord(v).map_err(|m| (format!("{}.{axis}", element()), m))
        })
}

/// Each of x, y, z an angle within ±[`MAX_ANGLE_DEG`].
fn angles(p: &Xyz, element: &dyn Fn() -> String) -> std::result::Result<(), Violation> {
    [("x", p.x), ("y", p.y), ("z", p.z)]
        .into_iter()
        .try_for_each(|(axis, v)| {
            limits::in_range(v, -MAX_ANGLE_DEG, MAX_ANGLE_DEG, "degrees")
                .map_err(|m| (format!("{}.{axis}", element()), m))
        })
}

/// The house schemas the loader reads (`metadata.schema`).
pub const SCHEMAS: [&str; 2] = ["1.0.0", "0.0.1"];

/// A loaded ProcTHOR house.
#[derive(Clone, Debug)]
pub struct LoadedHouse {
    /// The house.
    pub house: House,
    /// The agent pose in `metadata.agent`, when the file has one.
    pub agent: Option<Pose>,
    /// What was approximated or skipped, one sentence each.
    pub warnings: Vec<String>,
}

/// Loads a ProcTHOR house JSON file. A file larger than [`MAX_HOUSE_FILE_BYTES`] (16 MiB)
/// is refused before it is read; the house is checked against [`crate::limits`].
pub fn load_house(path: impl AsRef<Path>) -> Result<LoadedHouse> {
    let path = path.as_ref();
    let io = |source| SimError::Io {
        path: path.to_owned(),
        source,
    };
    let too_large = |bytes| SimError::FileTooLarge {
        path: path.to_owned(),
        bytes,
        limit: MAX_HOUSE_FILE_BYTES,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    if size > MAX_HOUSE_FILE_BYTES {
        return Err(too_large(size));
    }
    // A file that grows meanwhile, or is no regular file (a pipe, /dev/zero), is read only
    // up to the limit.
    let mut text = String::new();
    file.take(MAX_HOUSE_FILE_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(io)?;
    if text.len() as u64 > MAX_HOUSE_FILE_BYTES {
        return Err(too_large(text.len() as u64));
    }
    parse_house(&text, &path.display().to_string())
}

/// Parses ProcTHOR house JSON; `origin` names the source in errors. Text longer than
/// [`MAX_HOUSE_FILE_BYTES`] is refused unparsed, and every count and number of the house is
/// checked against [`crate::limits`] before the house is built from it.
pub fn parse_house(text: &str, origin: &str) -> Result<LoadedHouse> {
    if text.len() as u64 > MAX_HOUSE_FILE_BYTES {
        return Err(SimError::FileTooLarge {
            path: origin.into(),
            bytes: text.len() as u64,
            limit: MAX_HOUSE_FILE_BYTES,
        });
    }
    let j: JHouse = serde_json::from_str(text).map_err(|e| SimError::Json {
        path: origin.into(),
        line: e.line(),
        column: e.column(),
        message: {
            let m = e.to_string();
            m.rfind(" at line ")
                .map_or(m.clone(), |i| m[..i].to_owned())
        },
    })?;
    let invalid = |element: String, message: String| SimError::InvalidHouse {
        origin: origin.to_owned(),
        element,
        message,
    };
    check_limits(&j).map_err(|(element, message)| invalid(element, message))?;
    let mut warnings = Vec::new();
    if let Some(s) = j
        .metadata
        .as_ref()
        .and_then(|m| m.schema.as_deref())
        .filter(|s| !SCHEMAS.contains(s))
    {
        warnings.push(format!(
            "schema {s:?} is neither of {SCHEMAS:?}; reading it by its fields"
        ));
    }
    if j.rooms.is_empty() {
        return Err(invalid(
            "rooms".into(),
            "the house has no rooms; a house needs at least one room with a floorPolygon (is this an empty ProcTHOR scene?)".into(),
        ));
    }
    let mut rooms = Vec::with_capacity(j.rooms.len());
    for (i, r) in j.rooms.iter().enumerate() {
        let polygon: Vec<[f32; 2]> = r.floor_polygon.iter().map(|p| [p.x, p.z]).collect();
        validate_polygon(&polygon)
            .map_err(|m| invalid(format!("rooms[{i}] ({}).floorPolygon", r.id), m))?;
        let room_type = RoomType::parse(&r.room_type).ok_or_else(|| {
            invalid(
                format!("rooms[{i}] ({}).roomType", r.id),
                format!(
                    "{:?} is not one of Kitchen, LivingRoom, Bedroom, Bathroom",
                    r.room_type
                ),
            )
        })?;
        rooms.push(Room {
            id: r.id.clone(),
            room_type,
            polygon,
        });
    }

    // Walls: ProcTHOR lists each boundary once per side (room side and exterior side);
    // keep one segment per boundary, merging the openings of both sides.
    let mut walls: Vec<Wall> = Vec::new();
    let mut by_id: HashMap<String, usize> = HashMap::new();
    let mut by_key: HashMap<[i64; 4], usize> = HashMap::new();
    for (i, w) in j.walls.iter().enumerate() {
        if w.polygon.len() < 2 {
            return Err(invalid(
                format!("walls[{i}] ({}).polygon", w.id),
                "needs at least 2 points".into(),
            ));
        }
        if w.empty {
            continue; // an open-plan boundary
        }
        let a = [w.polygon[0].x, w.polygon[0].z];
        let b = w
            .polygon
            .iter()
            .map(|p| [p.x, p.z])
            .find(|p| (p[0] - a[0]).abs() + (p[1] - a[1]).abs() > 1e-4)
            .ok_or_else(|| {
                invalid(
                    format!("walls[{i}] ({}).polygon", w.id),
                    "has zero length".into(),
                )
            })?;
        let height = w
            .polygon
            .iter()
            .map(|p| p.y)
            .fold(0.0f32, f32::max)
            .max(1.0);
        let q = |v: f32| (v * 100.0).round() as i64;
        let mut key = [q(a[0]), q(a[1]), q(b[0]), q(b[1])];
        if (key[2], key[3]) < (key[0], key[1]) {
            key = [key[2], key[3], key[0], key[1]];
        }
        match by_key.get(&key) {
            Some(&k) => {
                by_id.insert(w.id.clone(), k);
            }
            None => {
                walls.push(Wall {
                    id: w.id.clone(),
                    a,
                    b,
                    height,
                    holes: Vec::new(),
                });
                by_key.insert(key, walls.len() - 1);
                by_id.insert(w.id.clone(), walls.len() - 1);
            }
        }
    }
    let mut objects: Vec<Object> = Vec::new();
    let tables = Tables::get();
    for (list, kind, name) in [
        (&j.doors, HoleKind::Door, "doors"),
        (&j.windows, HoleKind::Window, "windows"),
    ] {
        for (i, d) in list.iter().enumerate() {
            let Some(&wi) = by_id
                .get(&d.wall0)
                .or_else(|| d.wall1.as_ref().and_then(|w| by_id.get(w)))
            else {
                warnings.push(format!(
                    "{name}[{i}] ({}) names wall {:?}, which is missing or empty; skipped",
                    d.id, d.wall0
                ));
                continue;
            };
            let Some(corners) = d.corners() else {
                return Err(invalid(
                    format!("{name}[{i}] ({})", d.id),
                    "has neither holePolygon (schema 1.0.0) nor boundingBox {min, max} with assetOffset (schema 0.0.1)".into(),
                ));
            };
            if corners.len() < 2 {
                return Err(invalid(
                    format!("{name}[{i}] ({}).holePolygon", d.id),
                    "needs 2 corners".into(),
                ));
            }
            let (p, q) = (corners[0], corners[1]);
            // The hole is measured from the first point of the wall it names; when the kept
            // segment runs the other way, mirror it.
            let (wa, wb, len) = (walls[wi].a, walls[wi].b, walls[wi].length());
            let named_first = j
                .walls
                .iter()
                .find(|w| w.id == d.wall0)
                .and_then(|w| w.polygon.first())
                .map(|p0| [p0.x, p0.z]);
            let flip =
                named_first.is_some_and(|p0| (p0[0] - wa[0]).abs() + (p0[1] - wa[1]).abs() > 1e-3);
            let (mut t0, mut t1) = (p.x.min(q.x), p.x.max(q.x));
            if flip {
                (t0, t1) = (len - t1, len - t0);
            }
            let hole = Hole {
                t0: t0.clamp(0.0, len),
                t1: t1.clamp(0.0, len),
                y0: p.y.min(q.y),
                y1: p.y.max(q.y),
                kind,
            };
            walls[wi].holes.push(hole);
            // The door or window itself, as an object of its type.
            let asset = d.asset_id.as_deref().and_then(|a| tables.asset(a));
            let t = asset
                .map(|a| a.object_type)
                .unwrap_or(if kind == HoleKind::Door {
                    ObjectType::Doorway
                } else {
                    ObjectType::Window
                });
            let mid = (hole.t0 + hole.t1) / 2.0;
            let at = walls[wi].at(mid);
            let cy = d
                .asset_position
                .as_ref()
                .map_or((hole.y0 + hole.y1) / 2.0, |ap| ap.y);
            let dx = wb[0] - wa[0];
            let dz = wb[1] - wa[1];
            objects.push(Object {
                id: d.id.clone(),
                object_type: t,
                asset_id: d.asset_id.clone(),
                center: [at[0], cy, at[1]],
                size: [hole.t1 - hole.t0, hole.y1 - hole.y0, 0.1],
                yaw_deg: dx.atan2(dz).to_degrees() - 90.0,
                room: None,
                parent: None,
                support: Support::Structure,
            });
        }
    }
    for w in &mut walls {
        w.holes.sort_by(|a, b| a.t0.total_cmp(&b.t0));
    }

    fn add(
        o: &JObject,
        parent: Option<usize>,
        path: String,
        objects: &mut Vec<Object>,
        warnings: &mut Vec<String>,
    ) {
        let tables = Tables::get();
        let asset = o.asset_id.as_deref().and_then(|a| tables.asset(a));
        let prefix = o.id.split('|').next().unwrap_or(&o.id);
        let t = match asset
            .map(|a| a.object_type)
            .or_else(|| ObjectType::parse(prefix).ok())
        {
            Some(t) => t,
            None => {
                warnings.push(format!(
                    "{path} ({}): asset {:?} is not one of DDN's 109 object types; skipped",
                    o.id,
                    o.asset_id.as_deref().unwrap_or("?")
                ));
                return;
            }
        };
        let size = match asset {
            Some(a) => a.size,
            None => {
                warnings.push(format!(
                    "{path} ({}): unknown assetId {:?}; using the typical size of {t}",
                    o.id,
                    o.asset_id.as_deref().unwrap_or("")
                ));
                tables.typical_size(t)
            }
        };
        let pl = tables.placement(t);
        let support = if pl.structure {
            Support::Structure
        } else if parent.is_some() {
            Support::On
        } else if pl.wall {
            Support::Wall
        } else {
            Support::Floor
        };
        objects.push(Object {
            id: o.id.clone(),
            object_type: t,
            asset_id: o.asset_id.clone(),
            center: [o.position.x, o.position.y, o.position.z],
            size,
            yaw_deg: o.rotation.as_ref().map_or(0.0, JRotation::yaw_deg),
            room: None,
            parent,
            support,
        });
        let me = objects.len() - 1;
        for (k, c) in o.children.iter().enumerate() {
            add(
                c,
                Some(me),
                format!("{path}.children[{k}]"),
                objects,
                warnings,
            );
        }
    }
    for (i, o) in j.objects.iter().enumerate() {
        add(
            o,
            None,
            format!("objects[{i}]"),
            &mut objects,
            &mut warnings,
        );
    }
    let ceiling_m = walls.iter().map(|w| w.height).fold(2.5f32, f32::max);
    let mut house = House {
        name: origin.to_owned(),
        rooms,
        walls,
        objects,
        ceiling_m,
    };
    for k in 0..house.objects.len() {
        let p = house.objects[k].planar();
        house.objects[k].room = house.room_at(p);
    }
    house.validate()?;
    let agent = j.metadata.and_then(|m| m.agent).map(|a| {
        Pose::from_metres(
            a.position.x,
            a.position.z,
            a.rotation.map_or(0.0, |r| r.y),
            a.horizon,
        )
    });
    Ok(LoadedHouse {
        house,
        agent,
        warnings,
    })
}

/// One house of a JSON-lines dataset file.
#[derive(Clone, Debug)]
pub struct HouseLine {
    /// Its index: the 0-based line number (ProcTHOR-10K's house index).
    pub index: usize,
    /// The house.
    pub house: LoadedHouse,
    /// The line's text, the JSON AI2-THOR takes as `scene`.
    pub json: String,
}

/// Reads the houses `indices` of a JSON-lines dataset file (one ProcTHOR house per line,
/// ProcTHOR-10K's `train.jsonl.gz`, `val.jsonl.gz`, `test.jsonl.gz`), gzip-compressed
/// (detected by its magic bytes, whatever the file is called) or plain, in index order.
///
/// The file is streamed up to the last index asked for; each line is held to
/// [`MAX_HOUSE_FILE_BYTES`]. An index past the end is an error that says how many houses the
/// file has; a house that does not parse names the file and its line (index + 1).
pub fn load_house_lines(path: impl AsRef<Path>, indices: &[usize]) -> Result<Vec<HouseLine>> {
    let path = path.as_ref();
    let io = |source| SimError::Io {
        path: path.to_owned(),
        source,
    };
    let wanted: BTreeSet<usize> = indices.iter().copied().collect();
    let Some(&last) = wanted.last() else {
        return Ok(Vec::new());
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut magic = Vec::with_capacity(2);
    (&mut file).take(2).read_to_end(&mut magic).map_err(io)?;
    let head = std::io::Cursor::new(magic.clone()).chain(file);
    let mut reader: Box<dyn BufRead> = if magic == [0x1f, 0x8b] {
        Box::new(BufReader::new(flate2::read::MultiGzDecoder::new(head)))
    } else {
        Box::new(BufReader::new(head))
    };
    let mut out = Vec::with_capacity(wanted.len());
    let mut buf = Vec::new();
    for index in 0..=last {
        buf.clear();
        let got = (&mut reader)
            .take(MAX_HOUSE_FILE_BYTES + 2)
            .read_until(b'\n', &mut buf)
            .map_err(io)?;
        let line = index + 1;
        if got == 0 || (buf.iter().all(u8::is_ascii_whitespace) && at_end(&mut reader)) {
            let missing: Vec<String> = wanted.range(index..).map(|i| i.to_string()).collect();
            return Err(SimError::InvalidHouse {
                origin: path.display().to_string(),
                element: format!("house {}", missing.join(", ")),
                message: format!(
                    "the file has {index} houses (one per line), so valid indices are 0..{index}"
                ),
            });
        }
        if buf.len() as u64 > MAX_HOUSE_FILE_BYTES + 1 {
            return Err(SimError::FileTooLarge {
                path: format!("{} line {line}", path.display()).into(),
                bytes: buf.len() as u64,
                limit: MAX_HOUSE_FILE_BYTES,
            });
        }
        if !wanted.contains(&index) {
            continue;
        }
        let text = std::str::from_utf8(&buf).map_err(|e| SimError::Json {
            path: path.to_owned(),
            line,
            column: e.valid_up_to() + 1,
            message: "not UTF-8 text".into(),
        })?;
        let text = text.trim_end();
        let origin = format!("{} line {line} (house {index})", path.display());
        let house = parse_house(text, &origin).map_err(|e| match e {
            SimError::Json {
                column, message, ..
            } => SimError::Json {
                path: path.to_owned(),
                line,
                column,
                message: format!("house {index}: {message}"),
            },
            other => other,
        })?;
        out.push(HouseLine {
            index,
            house,
            json: text.to_owned(),
        });
    }
    Ok(out)
}

/// Whether nothing but whitespace is left.
fn at_end(reader: &mut dyn BufRead) -> bool {
    loop {
        match reader.fill_buf() {
            Ok([]) | Err(_) => return true,
            Ok(b) => {
                let n = b.len();
                if !b.iter().all(u8::is_ascii_whitespace) {
                    return false;
                }
                reader.consume(n);
            }
        }
    }
}

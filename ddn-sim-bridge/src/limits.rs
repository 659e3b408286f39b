//! The valid range of every house dimension.
//!
//! A house comes from a file anyone can write, so every number that sizes something — the
//! navigation lattice (one node per 0.05 m), the obstacle buckets, the floor cells and
//! triangles of the scene — is checked against these limits before anything is built from
//! it: [`load_house`](crate::load_house) checks the file's size before reading it,
//! [`parse_house`](crate::parse_house) checks counts and numbers right after the JSON is
//! read, and [`House::check_limits`](crate::House::check_limits) (the first step of
//! [`House::validate`](crate::House::validate), and of [`NavGrid`](crate::NavGrid) and
//! [`Scene`](crate::Scene) building) checks the house itself, whatever made it. Each error
//! names the house, the element, the value and the valid range.
//!
//! The limits sit well above real houses, and so bound memory and time:
//!
//! | quantity | valid range | real houses |
//! | --- | --- | --- |
//! | house file | at most [`MAX_HOUSE_FILE_BYTES`] (16 MiB) | ProcTHOR houses < 1 MB; `train_4.json` 79 kB |
//! | every coordinate (x, y, z) | finite, within ±[`MAX_COORD_M`] (1,000 m) | 0 – 15 m |
//! | house extent (floors and walls), per side | at most [`MAX_EXTENT_M`] (64 m) | `train_4.json` 14.7 m; generated ≤ 25.4 m over 120,000 seeds, ≤ 63 m by construction |
//! | wall height, ceiling | within [0, [`MAX_HEIGHT_M`]] (20 m) | 2.5 – 4.2 m |
//! | opening (hole) in a wall | along the wall within [0, length], heights within ±20 m | doors 0 – 2.1 m |
//! | each side of an object's box | within [0, [`MAX_OBJECT_SIZE_M`]] (16 m) | largest ProcTHOR asset 3.07 m |
//! | angles (object yaw, rotations and horizon in a file) | within ±[`MAX_ANGLE_DEG`] (3,600°, ten turns) | 0 – 360° |
//! | rooms | 1 – [`MAX_ROOMS`] (64) | ProcTHOR-10K ≤ 10 |
//! | points of a floor polygon | at most [`MAX_POLYGON_POINTS`] (64) | ≤ 10 in the samples |
//! | walls (file: wall faces, each boundary from both sides) | at most [`MAX_WALLS`] (1,024) | `train_4.json` 38; generated ≤ 62 |
//! | objects, counting doors, windows and children; holes | at most [`MAX_OBJECTS`] (4,096) | `train_4.json` 104; generated ≤ 213 |
//!
//! With these, the lattice of the largest house has at most 1,281 × 1,281 nodes (3.3 MB of
//! move bits, 6.6 MB per distance map), the scene at most a few hundred thousand triangles,
//! and every check is linear in the house except the polygon rules, which are quadratic in
//! at most 64 points.

/// Largest house file [`load_house`](crate::load_house) reads, and the largest house text
/// [`parse_house`](crate::parse_house) parses: 16 MiB.
pub const MAX_HOUSE_FILE_BYTES: u64 = 16 * 1024 * 1024;

/// Largest absolute value of any coordinate, metres.
pub const MAX_COORD_M: f32 = 1000.0;

/// Largest side of the house's bounding box (floors and walls together), metres.
pub const MAX_EXTENT_M: f32 = 64.0;

/// Largest wall height and ceiling height, and the largest height of an opening above or
/// below the floor, metres.
pub const MAX_HEIGHT_M: f32 = 20.0;

/// Largest absolute value of an angle (object yaw; rotations and the agent's horizon in a
/// file), degrees.
pub const MAX_ANGLE_DEG: f32 = 3600.0;

/// Largest side of an object's bounding box, metres.
pub const MAX_OBJECT_SIZE_M: f32 = 16.0;

/// Most rooms in a house.
pub const MAX_ROOMS: usize = 64;

/// Most points in a floor polygon.
pub const MAX_POLYGON_POINTS: usize = 64;

/// Most walls in a house (in a file: wall entries, which list each boundary once per side).
pub const MAX_WALLS: usize = 1024;

/// Most objects in a house, counting doors, windows and objects standing on others; also the
/// most openings in all walls together.
pub const MAX_OBJECTS: usize = 4096;

/// Checks that `v` is a finite coordinate within ±[`MAX_COORD_M`]; the message names the
/// value and the range.
pub(crate) fn coord(v: f32) -> Result<(), String> {
    in_range(v, -MAX_COORD_M, MAX_COORD_M, "m")
}

/// Checks that `v` is finite and within `lo..=hi`; the message names the value, the range
/// and the unit.
pub(crate) fn in_range(v: f32, lo: f32, hi: f32, unit: &str) -> Result<(), String> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(format!(
            "{} {unit} is outside the valid range [{lo}, {hi}] {unit}",
            number(v)
        ))
    }
}

/// `v` for a message: plain when moderate, in exponent form when huge or tiny.
pub(crate) fn number(v: f32) -> String {
    if v != 0.0 && v.is_finite() && !(1e-3..1e6).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// Checks a count against its limit; the message names both.
pub(crate) fn count(n: usize, max: usize, what: &str) -> Result<(), String> {
    if n <= max {
        Ok(())
    } else {
        Err(format!("{n} {what}; at most {max} are valid"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_reject_non_finite_and_large_values() {
        assert!(coord(999.0).is_ok() && coord(-1000.0).is_ok());
        let m = coord(1e30).unwrap_err();
        assert_eq!(m, "1e30 m is outside the valid range [-1000, 1000] m");
        assert!(coord(f32::NAN).is_err() && coord(f32::INFINITY).is_err());
        assert!(count(64, MAX_ROOMS, "rooms").is_ok());
        assert_eq!(
            count(65, MAX_ROOMS, "rooms").unwrap_err(),
            "65 rooms; at most 64 are valid"
        );
    }
}

//! Planar geometry on the floor plane (x, z): segments, oriented rectangles, polygons.

use serde::{Deserialize, Serialize};

/// A point or vector on the floor plane, in metres.
pub type P2 = [f32; 2];

fn sub(a: P2, b: P2) -> P2 {
    [a[0] - b[0], a[1] - b[1]]
}

fn dot(a: P2, b: P2) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}

fn cross(a: P2, b: P2) -> f32 {
    a[0] * b[1] - a[1] * b[0]
}

/// Distance from point `p` to segment `a`–`b`.
pub fn point_segment_distance(p: P2, a: P2, b: P2) -> f32 {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = if len2 > 0.0 {
        (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = [a[0] + t * ab[0], a[1] + t * ab[1]];
    let d = sub(p, q);
    dot(d, d).sqrt()
}

/// Whether segments `a`–`b` and `c`–`d` intersect (touching counts).
pub fn segments_intersect(a: P2, b: P2, c: P2, d: P2) -> bool {
    let d1 = cross(sub(b, a), sub(c, a));
    let d2 = cross(sub(b, a), sub(d, a));
    let d3 = cross(sub(d, c), sub(a, c));
    let d4 = cross(sub(d, c), sub(b, c));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    let on = |p: P2, q: P2, r: P2| {
        cross(sub(q, p), sub(r, p)).abs() <= 1e-9
            && r[0] >= p[0].min(q[0]) - 1e-9
            && r[0] <= p[0].max(q[0]) + 1e-9
            && r[1] >= p[1].min(q[1]) - 1e-9
            && r[1] <= p[1].max(q[1]) + 1e-9
    };
    on(a, b, c) || on(a, b, d) || on(c, d, a) || on(c, d, b)
}

/// Distance between segments `a`–`b` and `c`–`d` (0 when they cross).
pub fn segment_segment_distance(a: P2, b: P2, c: P2, d: P2) -> f32 {
    if segments_intersect(a, b, c, d) {
        return 0.0;
    }
    point_segment_distance(a, c, d)
        .min(point_segment_distance(b, c, d))
        .min(point_segment_distance(c, a, b))
        .min(point_segment_distance(d, a, b))
}

/// An oriented rectangle on the floor: an object's footprint.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Obb {
    /// Centre.
    pub center: P2,
    /// Half extents along the rectangle's own axes (x, z before rotation).
    pub half: P2,
    /// Rotation about +y in degrees (AI2-THOR's yaw: +90 turns +z into +x).
    pub yaw_deg: f32,
}

impl Obb {
    /// The rectangle's unit axes in world coordinates (its local x and z).
    pub fn axes(&self) -> (P2, P2) {
        let (s, c) = self.yaw_deg.to_radians().sin_cos();
        // Local +z (forward) maps to (sin, cos); local +x to (cos, -sin).
        ([c, -s], [s, c])
    }

    fn local(&self, p: P2) -> P2 {
        let (ax, az) = self.axes();
        let d = sub(p, self.center);
        [dot(d, ax), dot(d, az)]
    }

    /// The four corners, counter-clockwise in local coordinates.
    pub fn corners(&self) -> [P2; 4] {
        let (ax, az) = self.axes();
        let [hx, hz] = self.half;
        let at = |sx: f32, sz: f32| {
            [
                self.center[0] + sx * hx * ax[0] + sz * hz * az[0],
                self.center[1] + sx * hx * ax[1] + sz * hz * az[1],
            ]
        };
        [at(-1.0, -1.0), at(1.0, -1.0), at(1.0, 1.0), at(-1.0, 1.0)]
    }

    /// Radius of the circle around the centre that contains the rectangle.
    pub fn bounding_radius(&self) -> f32 {
        (self.half[0] * self.half[0] + self.half[1] * self.half[1]).sqrt()
    }

    /// Distance from `p` to the rectangle (0 inside).
    pub fn point_distance(&self, p: P2) -> f32 {
        let l = self.local(p);
        let dx = (l[0].abs() - self.half[0]).max(0.0);
        let dz = (l[1].abs() - self.half[1]).max(0.0);
        (dx * dx + dz * dz).sqrt()
    }

    /// Whether `p` lies inside (or on) the rectangle.
    pub fn contains(&self, p: P2) -> bool {
        let l = self.local(p);
        l[0].abs() <= self.half[0] && l[1].abs() <= self.half[1]
    }

    /// Distance from segment `a`–`b` to the rectangle (0 when they touch). Exact: for two
    /// disjoint convex shapes the closest pair involves a vertex of one of them.
    pub fn segment_distance(&self, a: P2, b: P2) -> f32 {
        if self.contains(a) || self.contains(b) {
            return 0.0;
        }
        let c = self.corners();
        let mut best = f32::INFINITY;
        for i in 0..4 {
            let (p, q) = (c[i], c[(i + 1) % 4]);
            best = best.min(segment_segment_distance(a, b, p, q));
            if best == 0.0 {
                break;
            }
        }
        best
    }
}

/// Whether `p` lies inside the polygon (even-odd rule; points on an edge may go either way).
pub fn point_in_polygon(p: P2, poly: &[P2]) -> bool {
    let mut inside = false;
    let n = poly.len();
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if p[0] < x {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// Signed area of a polygon (positive when counter-clockwise in the x–z plane).
pub fn polygon_area(poly: &[P2]) -> f32 {
    let n = poly.len();
    (0..n)
        .map(|i| cross(poly[i], poly[(i + 1) % n]))
        .sum::<f32>()
        / 2.0
}

/// Triangulates a simple polygon by ear clipping; returns index triples.
pub fn triangulate(poly: &[P2]) -> Vec<[usize; 3]> {
    let n = poly.len();
    if n < 3 {
        return Vec::new();
    }
    let ccw = polygon_area(poly) > 0.0;
    let mut idx: Vec<usize> = if ccw {
        (0..n).collect()
    } else {
        (0..n).rev().collect()
    };
    let mut out = Vec::with_capacity(n - 2);
    let mut guard = 0;
    while idx.len() > 3 && guard < n * n {
        guard += 1;
        let m = idx.len();
        let mut clipped = false;
        for i in 0..m {
            let (ia, ib, ic) = (idx[(i + m - 1) % m], idx[i], idx[(i + 1) % m]);
            let (a, b, c) = (poly[ia], poly[ib], poly[ic]);
            if cross(sub(b, a), sub(c, b)) <= 0.0 {
                continue; // reflex or degenerate corner
            }
            // A vertex inside the ear or on its border (a reflex corner touching the diagonal)
            // forbids it.
            let inside = idx.iter().any(|&k| {
                let p = poly[k];
                k != ia && k != ib && k != ic && p != a && p != b && p != c && {
                    cross(sub(b, a), sub(p, a)) >= 0.0
                        && cross(sub(c, b), sub(p, b)) >= 0.0
                        && cross(sub(a, c), sub(p, c)) >= 0.0
                }
            });
            if inside {
                continue;
            }
            out.push([ia, ib, ic]);
            idx.remove(i);
            clipped = true;
            break;
        }
        if !clipped {
            // Collinear leftovers: drop a middle vertex and go on.
            idx.remove(0);
        }
    }
    if idx.len() == 3 {
        out.push([idx[0], idx[1], idx[2]]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances() {
        assert_eq!(
            point_segment_distance([0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]),
            1.0
        );
        assert_eq!(
            point_segment_distance([3.0, 0.0], [-1.0, 0.0], [1.0, 0.0]),
            2.0
        );
        assert_eq!(
            segment_segment_distance([0.0, -1.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]),
            0.0
        );
        let b = Obb {
            center: [0.0, 0.0],
            half: [1.0, 0.5],
            yaw_deg: 90.0,
        };
        // Rotated by 90°: the long side now runs along z.
        assert!((b.point_distance([0.0, 1.5]) - 0.5).abs() < 1e-5);
        assert!((b.point_distance([1.0, 0.0]) - 0.5).abs() < 1e-5);
        assert!(b.contains([0.0, 0.9]));
        assert!((b.segment_distance([2.0, -3.0], [2.0, 3.0]) - 1.5).abs() < 1e-5);
        assert_eq!(b.segment_distance([-2.0, 0.0], [2.0, 0.0]), 0.0);
    }

    #[test]
    fn polygons() {
        let l = [
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 2.0],
            [0.0, 2.0],
        ];
        assert!(point_in_polygon([0.5, 1.5], &l));
        assert!(!point_in_polygon([1.5, 1.5], &l));
        assert_eq!(polygon_area(&l), 3.0);
        let tris = triangulate(&l);
        assert_eq!(tris.len(), 4);
        let area: f32 = tris
            .iter()
            .map(|t| polygon_area(&[l[t[0]], l[t[1]], l[t[2]]]).abs())
            .sum();
        assert!((area - 3.0).abs() < 1e-5);
        let mut cw = l;
        cw.reverse();
        assert_eq!(triangulate(&cw).len(), 4);
    }
}

//! Where a shape can appear in the image: a convex polygon, in pixels, that contains its
//! projection, so the renderer casts rays only at the pixels inside it, row span by row span.

/// Most vertices a footprint holds (the hull of eight points).
const MAX_VERTICES: usize = 8;

/// A convex polygon in pixel coordinates (u right, v down), counter-clockwise in those axes, or
/// the whole image when the shape comes too close to the camera to project.
#[derive(Debug, Clone, Copy)]
pub struct Footprint {
    vertices: [[f32; 2]; MAX_VERTICES],
    len: usize,
    /// Smallest and largest v of the vertices.
    v_range: (f32, f32),
    /// Whether it covers the whole image.
    everywhere: bool,
}

fn cross(o: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

impl Footprint {
    /// Covers every pixel.
    pub const EVERYWHERE: Footprint = Footprint {
        vertices: [[0.0; 2]; MAX_VERTICES],
        len: 0,
        v_range: (f32::NEG_INFINITY, f32::INFINITY),
        everywhere: true,
    };

    /// The convex hull of `points` (at most eight; monotone chain).
    ///
    /// ```
    /// use dexflow_operators::sources::sim_rig::footprint::Footprint;
    /// let mut square = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [2.0, 2.0]];
    /// let f = Footprint::hull(&mut square);
    /// assert_eq!(f.row_span(1.0), Some((0.0, 4.0)));
    /// assert_eq!(f.row_span(5.0), None);
    /// ```
    pub fn hull(points: &mut [[f32; 2]]) -> Footprint {
        let n = points.len().min(MAX_VERTICES);
        let points = &mut points[..n];
        points.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
        let mut hull = [[0.0f32; 2]; 2 * MAX_VERTICES];
        let mut k = 0;
        for &p in points.iter() {
            while k >= 2 && cross(hull[k - 2], hull[k - 1], p) <= 0.0 {
                k -= 1;
            }
            hull[k] = p;
            k += 1;
        }
        let lower = k + 1;
        for &p in points.iter().rev().skip(1) {
            while k >= lower && cross(hull[k - 2], hull[k - 1], p) <= 0.0 {
                k -= 1;
            }
            hull[k] = p;
            k += 1;
        }
        // The last point repeats the first.
        let len = k.saturating_sub(1).clamp(usize::from(n > 0), MAX_VERTICES);
        let mut f = Footprint {
            vertices: [[0.0; 2]; MAX_VERTICES],
            len,
            v_range: (f32::INFINITY, f32::NEG_INFINITY),
            everywhere: false,
        };
        for (v, &p) in f.vertices.iter_mut().zip(&hull[..len]) {
            *v = p;
            f.v_range = (f.v_range.0.min(p[1]), f.v_range.1.max(p[1]));
        }
        f
    }

    /// Smallest and largest v covered.
    pub fn v_range(&self) -> (f32, f32) {
        self.v_range
    }

    /// Whether it covers the whole image.
    pub fn is_everywhere(&self) -> bool {
        self.everywhere
    }

    /// The u interval the polygon covers on the row at `v` (`None` off the polygon;
    /// `(-inf, inf)` for [`Footprint::EVERYWHERE`]).
    pub fn row_span(&self, v: f32) -> Option<(f32, f32)> {
        if self.everywhere {
            return Some((f32::NEG_INFINITY, f32::INFINITY));
        }
        if self.len == 0 || v < self.v_range.0 || v > self.v_range.1 {
            return None;
        }
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for i in 0..self.len {
            let p = self.vertices[i];
            let q = self.vertices[(i + 1) % self.len];
            if (p[1] - v) * (q[1] - v) <= 0.0 {
                let u = if p[1] == q[1] {
                    lo = lo.min(p[0].min(q[0]));
                    hi = hi.max(p[0].max(q[0]));
                    continue;
                } else {
                    p[0] + (v - p[1]) * (q[0] - p[0]) / (q[1] - p[1])
                };
                lo = lo.min(u);
                hi = hi.max(u);
            }
        }
        if self.len == 1 {
            let p = self.vertices[0];
            return (p[1] == v).then_some((p[0], p[0]));
        }
        (lo <= hi).then_some((lo, hi))
    }
}

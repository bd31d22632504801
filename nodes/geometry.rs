//! Detector and pose geometry, kept apart from ray marching (as in nanodrr). World coordinates
//! are DICOM patient coordinates: LPS, millimetres.

use serde::{Deserialize, Serialize};

pub type Vec3 = [f64; 3];

pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}
pub fn normalize(a: Vec3) -> Vec3 {
    let n = norm(a);
    if n > 0.0 { scale(a, 1.0 / n) } else { a }
}

/// An affine map `y = m x + t`; `m` is row-major.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Affine {
    pub m: [[f64; 3]; 3],
    pub t: Vec3,
}

impl Affine {
    pub const IDENTITY: Affine = Affine {
        m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };

    pub fn apply(&self, x: Vec3) -> Vec3 {
        add(self.linear(x), self.t)
    }
    pub fn linear(&self, x: Vec3) -> Vec3 {
        [dot(self.m[0], x), dot(self.m[1], x), dot(self.m[2], x)]
    }
    pub fn then(&self, next: &Affine) -> Affine {
        // next(self(x)) = next.m (m x + t) + next.t
        let mut m = [[0.0; 3]; 3];
        for (r, row) in m.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| next.m[r][k] * self.m[k][c]).sum();
            }
        }
        Affine {
            m,
            t: next.apply(self.t),
        }
    }
    pub fn determinant(&self) -> f64 {
        let m = &self.m;
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }
    /// None when the map is singular.
    pub fn inverse(&self) -> Option<Affine> {
        let d = self.determinant();
        if d.abs() < 1e-300 || !d.is_finite() {
            return None;
        }
        let m = &self.m;
        let inv = [
            [
                (m[1][1] * m[2][2] - m[1][2] * m[2][1]) / d,
                (m[0][2] * m[2][1] - m[0][1] * m[2][2]) / d,
                (m[0][1] * m[1][2] - m[0][2] * m[1][1]) / d,
            ],
            [
                (m[1][2] * m[2][0] - m[1][0] * m[2][2]) / d,
                (m[0][0] * m[2][2] - m[0][2] * m[2][0]) / d,
                (m[0][2] * m[1][0] - m[0][0] * m[1][2]) / d,
            ],
            [
                (m[1][0] * m[2][1] - m[1][1] * m[2][0]) / d,
                (m[0][1] * m[2][0] - m[0][0] * m[2][1]) / d,
                (m[0][0] * m[1][1] - m[0][1] * m[1][0]) / d,
            ],
        ];
        let lin = Affine {
            m: inv,
            t: [0.0; 3],
        };
        let t = scale(lin.apply(self.t), -1.0);
        Some(Affine { m: inv, t })
    }
}

/// Where rays come from: a point source (cone beam) or a direction (parallel beam, the limit of
/// a source at infinity).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Source {
    Point(Vec3),
    /// Unit direction from the source side towards the detector.
    Direction(Vec3),
}

/// One view, everything in world millimetres: the detector's pixel lattice and the source.
/// Pixel (row r, col c) has its centre at `pixel00 + c * col_step + r * row_step`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Projection {
    pub rows: usize,
    pub cols: usize,
    pub source: Source,
    pub pixel00_in_world: Vec3,
    pub col_step_in_world: Vec3,
    pub row_step_in_world: Vec3,
}

impl Projection {
    pub fn pixel_centre(&self, row: f64, col: f64) -> Vec3 {
        add(
            self.pixel00_in_world,
            add(
                scale(self.col_step_in_world, col),
                scale(self.row_step_in_world, row),
            ),
        )
    }

    /// Detector normal pointing from the detector towards the source.
    pub fn normal(&self) -> Vec3 {
        normalize(cross(self.row_step_in_world, self.col_step_in_world))
    }

    /// (row, col) where the ray through `point_in_world` meets the detector; None if the point
    /// is not in front of the source.
    pub fn project(&self, point_in_world: Vec3) -> Option<(f64, f64)> {
        let n = cross(self.col_step_in_world, self.row_step_in_world);
        let (origin, dir) = match self.source {
            Source::Point(s) => (s, sub(point_in_world, s)),
            Source::Direction(d) => (point_in_world, d),
        };
        let denom = dot(n, dir);
        if denom.abs() < 1e-300 {
            return None;
        }
        let t = dot(n, sub(self.pixel00_in_world, origin)) / denom;
        if matches!(self.source, Source::Point(_)) && t <= 0.0 {
            return None;
        }
        let hit = sub(add(origin, scale(dir, t)), self.pixel00_in_world);
        // Solve hit = c * col_step + r * row_step (least squares on the 2D lattice).
        let (a, b) = (self.col_step_in_world, self.row_step_in_world);
        let (aa, ab, bb) = (dot(a, a), dot(a, b), dot(b, b));
        let det = aa * bb - ab * ab;
        if det.abs() < 1e-300 {
            return None;
        }
        let (ha, hb) = (dot(hit, a), dot(hit, b));
        let col = (ha * bb - hb * ab) / det;
        let row = (hb * aa - ha * ab) / det;
        Some((row, col))
    }

    /// The 3x4 matrix P with (c*w, r*w, w) = P (x, y, z, 1) for a cone beam: pixel column and
    /// row of a world point. None for parallel beams (their matrix is affine; see `project`).
    pub fn matrix(&self) -> Option<[[f64; 4]; 3]> {
        let Source::Point(s) = self.source else {
            return None;
        };
        // World point x maps to pixel (r,c) when x - s is parallel to p00 + c a + r b - s.
        // With B = [a b (p00 - s)] (columns), (c, r, 1) * w = B^-1 (x - s).
        let (a, b, o) = (
            self.col_step_in_world,
            self.row_step_in_world,
            sub(self.pixel00_in_world, s),
        );
        let bmat = Affine {
            m: [[a[0], b[0], o[0]], [a[1], b[1], o[1]], [a[2], b[2], o[2]]],
            t: [0.0; 3],
        };
        let inv = bmat.inverse()?;
        let ts = inv.linear(s);
        let mut p = [[0.0; 4]; 3];
        for r in 0..3 {
            p[r][..3].copy_from_slice(&inv.m[r]);
            p[r][3] = -ts[r];
        }
        Some(p)
    }
}

/// A cone-beam view by plastimatch's `drr` parameters (see README: Geometry). In RON, fields
/// left out take their defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConeBeam {
    /// Source to axis (isocentre) distance, mm.
    pub sad_mm: f64,
    /// Source to image (detector) distance, mm.
    pub sid_mm: f64,
    /// Detector pixels (rows, cols).
    pub dim: [usize; 2],
    /// Detector size (rows, cols), mm.
    pub detector_size_mm: [f64; 2],
    /// Pixel (row, col) where the central ray hits; None: the detector centre.
    pub image_center_px: Option<[f64; 2]>,
    pub isocenter_mm: Vec3,
    pub gantry_angle_deg: f64,
    /// Detector normal (towards the source); overrides the gantry angle when set.
    pub nrm: Option<Vec3>,
    /// Direction of the detector's top row.
    pub vup: Vec3,
    /// Source at infinity: parallel rays along the central axis.
    pub parallel: bool,
}

impl Default for ConeBeam {
    fn default() -> Self {
        ConeBeam {
            sad_mm: 1000.0,
            sid_mm: 1500.0,
            dim: [512, 512],
            detector_size_mm: [600.0, 600.0],
            image_center_px: None,
            isocenter_mm: [0.0; 3],
            gantry_angle_deg: 0.0,
            nrm: None,
            vup: [0.0, 0.0, 1.0],
            parallel: false,
        }
    }
}

impl ConeBeam {
    /// `n` views at gantry angles `gantry_angle_deg + i * spacing_deg` (default spacing: 360 / n),
    /// as `drr render --num-angles n --gantry-angle-spacing s` renders them. A view with a fixed
    /// `nrm` does not turn: it is one view.
    pub fn sweep(&self, n: usize, spacing_deg: Option<f64>) -> Vec<ConeBeam> {
        let n = if self.nrm.is_some() { n.min(1) } else { n };
        let spacing = spacing_deg.unwrap_or(360.0 / n.max(1) as f64);
        (0..n)
            .map(|i| ConeBeam {
                gantry_angle_deg: self.gantry_angle_deg + i as f64 * spacing,
                ..self.clone()
            })
            .collect()
    }

    /// Unit vector from the isocentre towards the source.
    pub fn source_direction(&self) -> Vec3 {
        match self.nrm {
            Some(n) => normalize(n),
            None => {
                // plastimatch's convention: gantry 0 puts the source on the patient's left
                // (+x in LPS); increasing angles move it to anterior (-y), right, posterior.
                let a = self.gantry_angle_deg.to_radians();
                [a.cos(), -a.sin(), 0.0]
            }
        }
    }

    pub fn projection(&self) -> Projection {
        let n = self.source_direction();
        let source = add(self.isocenter_mm, scale(n, self.sad_mm));
        let centre = sub(source, scale(n, self.sid_mm));
        // Detector axes as plastimatch builds them: up = vup made orthogonal to n, rows run
        // against it (row 0 at the top), columns along up x n.
        let up = normalize(sub(self.vup, scale(n, dot(self.vup, n))));
        let right = cross(up, n);
        let [rows, cols] = self.dim;
        let ps_row = self.detector_size_mm[0] / rows as f64;
        let ps_col = self.detector_size_mm[1] / cols as f64;
        let [ic_r, ic_c] = self
            .image_center_px
            .unwrap_or([(rows as f64 - 1.0) / 2.0, (cols as f64 - 1.0) / 2.0]);
        let col_step = scale(right, ps_col);
        let row_step = scale(up, -ps_row);
        let pixel00 = sub(sub(centre, scale(col_step, ic_c)), scale(row_step, ic_r));
        let src = if self.parallel {
            Source::Direction(scale(n, -1.0))
        } else {
            Source::Point(source)
        };
        Projection {
            rows,
            cols,
            source: src,
            pixel00_in_world: pixel00,
            col_step_in_world: col_step,
            row_step_in_world: row_step,
        }
    }
}

/// A rigid pose applied to the volume in the world: `x' = R (x - centre) + centre + t`, with
/// R = Rz Ry Rx (rotations about the world axes, applied x first), angles in degrees. The
/// registration loop changes this per frame; the bricks on the devices do not move.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    #[serde(default)]
    pub rotation_deg: Vec3,
    #[serde(default)]
    pub translation_mm: Vec3,
    /// The fixed point of the rotation; None: the volume's centre.
    #[serde(default)]
    pub centre_mm: Option<Vec3>,
}

pub fn rotation_xyz_deg(r: Vec3) -> [[f64; 3]; 3] {
    let (a, b, c) = (r[0].to_radians(), r[1].to_radians(), r[2].to_radians());
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, a.cos(), -a.sin()],
        [0.0, a.sin(), a.cos()],
    ];
    let ry = [
        [b.cos(), 0.0, b.sin()],
        [0.0, 1.0, 0.0],
        [-b.sin(), 0.0, b.cos()],
    ];
    let rz = [
        [c.cos(), -c.sin(), 0.0],
        [c.sin(), c.cos(), 0.0],
        [0.0, 0.0, 1.0],
    ];
    let lin = |m| Affine { m, t: [0.0; 3] };
    lin(rx).then(&lin(ry)).then(&lin(rz)).m
}

impl Pose {
    /// The pose as a world-to-world map, given the volume's centre.
    pub fn world_from_volume(&self, volume_centre_mm: Vec3) -> Affine {
        let c = self.centre_mm.unwrap_or(volume_centre_mm);
        let r = Affine {
            m: rotation_xyz_deg(self.rotation_deg),
            t: [0.0; 3],
        };
        let rc = r.linear(c);
        Affine {
            m: r.m,
            t: add(sub(c, rc), self.translation_mm),
        }
    }

    pub fn is_identity(&self) -> bool {
        self.rotation_deg == [0.0; 3] && self.translation_mm == [0.0; 3]
    }
}

/// Why a view's geometry cannot be used. `field` names the value as the library spells it
/// (`sad_mm`, `detector_size_mm[0]`, `p`): [`GeometryError::message_as`] puts an app's own
/// name for it (a flag) in its place.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("geometry: {field} {value} must be positive and finite")]
    NotPositive { field: &'static str, value: f64 },
    #[error("geometry: {field}: {value} is not finite")]
    NotFinite { field: &'static str, value: f64 },
    #[error("geometry: {field} {rows}x{cols} has no pixels")]
    NoPixels {
        field: &'static str,
        rows: usize,
        cols: usize,
    },
    #[error("geometry: {field} must not be the zero vector")]
    ZeroVector { field: &'static str },
    #[error("geometry: {field} {vup:?} is parallel to the detector normal {normal:?}")]
    UpAlongNormal {
        field: &'static str,
        vup: Vec3,
        normal: Vec3,
    },
    #[error("geometry: the projection matrix's left 3x3 is singular")]
    SingularMatrix,
    #[error("geometry: detector rows and columns are parallel or zero")]
    FlatDetector,
    #[error("geometry: parallel rays run along the detector plane")]
    RaysAlongDetector,
    #[error("geometry: the volume pose is singular")]
    SingularPose,
}

impl GeometryError {
    /// The field holding the bad value, if one does.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            GeometryError::NotPositive { field, .. }
            | GeometryError::NotFinite { field, .. }
            | GeometryError::NoPixels { field, .. }
            | GeometryError::ZeroVector { field }
            | GeometryError::UpAlongNormal { field, .. } => Some(field),
            _ => None,
        }
    }

    /// The message with `name` in the field's place, without the `geometry:` prefix.
    pub fn message_as(&self, name: &str) -> String {
        match self {
            GeometryError::NotPositive { value, .. } => {
                format!("{name} {value} must be positive and finite")
            }
            GeometryError::NotFinite { value, .. } => {
                format!("{name}: {value} is not finite")
            }
            GeometryError::NoPixels { rows, cols, .. } => {
                format!("{name} {rows}x{cols} has no pixels")
            }
            GeometryError::ZeroVector { .. } => format!("{name} must not be the zero vector"),
            GeometryError::UpAlongNormal { vup, normal, .. } => {
                format!("{name} {vup:?} is parallel to the detector normal {normal:?}")
            }
            other => {
                let text = other.to_string();
                text.strip_prefix("geometry: ").unwrap_or(&text).to_string()
            }
        }
    }

    /// The message naming the field itself, without the `geometry:` prefix.
    pub fn message(&self) -> String {
        self.message_as(self.field().unwrap_or(""))
    }
}

fn finite_all(field: &'static str, v: &[f64]) -> Result<(), GeometryError> {
    match v.iter().find(|x| !x.is_finite()) {
        Some(&value) => Err(GeometryError::NotFinite { field, value }),
        None => Ok(()),
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), GeometryError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(GeometryError::NotPositive { field, value })
    }
}

impl Projection {
    /// A pinhole camera x ~ K (R X + t) (OpenCV convention: pixel (col, row) = (u, v), pixel
    /// centres at integer coordinates, row 0 at the top), with its detector placed `sid_mm` in
    /// front of the camera centre along the optical axis.
    pub fn from_camera(
        k: [[f64; 3]; 3],
        r: [[f64; 3]; 3],
        t: Vec3,
        rows: usize,
        cols: usize,
        sid_mm: f64,
    ) -> Result<Projection, GeometryError> {
        finite_all("k", &k.concat())?;
        finite_all("r", &r.concat())?;
        finite_all("t", &t)?;
        let kr = Affine { m: k, t: [0.0; 3] };
        let ra = Affine { m: r, t };
        let m = ra.then(&kr); // x ~ K R X + K t
        let p = [
            [m.m[0][0], m.m[0][1], m.m[0][2], m.t[0]],
            [m.m[1][0], m.m[1][1], m.m[1][2], m.t[1]],
            [m.m[2][0], m.m[2][1], m.m[2][2], m.t[2]],
        ];
        Projection::from_matrix(p, rows, cols, sid_mm)
    }

    /// A 3x4 projection matrix P with (c w, r w, w) = P (x, y, z, 1); the detector sits
    /// `sid_mm` in front of the camera centre along the principal axis.
    pub fn from_matrix(
        p: [[f64; 4]; 3],
        rows: usize,
        cols: usize,
        sid_mm: f64,
    ) -> Result<Projection, GeometryError> {
        finite_all("p", &p.concat())?;
        if rows == 0 || cols == 0 {
            return Err(GeometryError::NoPixels {
                field: "dim",
                rows,
                cols,
            });
        }
        positive("sid_mm", sid_mm)?;
        let mut m = Affine {
            m: [
                [p[0][0], p[0][1], p[0][2]],
                [p[1][0], p[1][1], p[1][2]],
                [p[2][0], p[2][1], p[2][2]],
            ],
            t: [p[0][3], p[1][3], p[2][3]],
        };
        // P and -P are the same camera; choose the sign that puts points in front at w > 0.
        if m.determinant() < 0.0 {
            m.m = m.m.map(|row| row.map(|v| -v));
            m.t = scale(m.t, -1.0);
        }
        let inv = m.inverse().ok_or(GeometryError::SingularMatrix)?;
        let centre = scale(inv.linear(m.t), -1.0);
        // Points X = C + w M^-1 (c, r, 1) have depth w / |m3| along the principal axis.
        let w = sid_mm * norm(m.m[2]);
        Ok(Projection {
            rows,
            cols,
            source: Source::Point(centre),
            pixel00_in_world: add(centre, scale(inv.linear([0.0, 0.0, 1.0]), w)),
            col_step_in_world: scale(inv.linear([1.0, 0.0, 0.0]), w),
            row_step_in_world: scale(inv.linear([0.0, 1.0, 0.0]), w),
        })
    }

    /// Checks that the view can be rendered: finite, non-degenerate, with pixels.
    pub fn validate(&self) -> Result<(), GeometryError> {
        if self.rows == 0 || self.cols == 0 {
            return Err(GeometryError::NoPixels {
                field: "rows x cols",
                rows: self.rows,
                cols: self.cols,
            });
        }
        match self.source {
            Source::Point(s) => finite_all("source (point)", &s)?,
            Source::Direction(d) => finite_all("source (direction)", &d)?,
        }
        finite_all("pixel00_in_world", &self.pixel00_in_world)?;
        finite_all("col_step_in_world", &self.col_step_in_world)?;
        finite_all("row_step_in_world", &self.row_step_in_world)?;
        if norm(cross(self.col_step_in_world, self.row_step_in_world)) < 1e-12 {
            return Err(GeometryError::FlatDetector);
        }
        if let Source::Direction(d) = self.source {
            if norm(d) < 1e-12 || dot(normalize(d), self.normal()).abs() < 1e-9 {
                return Err(GeometryError::RaysAlongDetector);
            }
        }
        Ok(())
    }

    /// The geometry of this view as JSON, for other tools to reuse (`--geometry-sidecar`).
    pub fn sidecar(&self) -> serde_json::Value {
        let (kind, source) = match self.source {
            Source::Point(s) => ("cone", serde_json::json!({ "source_mm": s })),
            Source::Direction(d) => ("parallel", serde_json::json!({ "ray_direction": d })),
        };
        let mut v = serde_json::json!({
            "format": "drr view geometry 1",
            "frame": "DICOM patient coordinates (LPS), millimetres",
            "beam": kind,
            "rows": self.rows,
            "cols": self.cols,
            "pixel": "pixel (row r, col c) has its centre at detector_origin_mm + c * u_mm + r * v_mm; row 0 is the top row of the image",
            "detector_origin_mm": self.pixel00_in_world,
            "u_mm": self.col_step_in_world,
            "v_mm": self.row_step_in_world,
            "detector_normal": self.normal(),
        });
        if let (Some(obj), serde_json::Value::Object(src)) = (v.as_object_mut(), source) {
            obj.extend(src);
            if let Some(p) = self.matrix() {
                obj.insert(
                    "projection_matrix".into(),
                    serde_json::json!({ "rows": p, "maps": "(c w, r w, w) = P (x, y, z, 1), world mm to pixel column c and row r" }),
                );
            }
        }
        v
    }
}

impl ConeBeam {
    /// Checks the parameters a user can get wrong, naming the field (`sad_mm`).
    pub fn validate(&self) -> Result<(), GeometryError> {
        positive("sad_mm", self.sad_mm)?;
        positive("sid_mm", self.sid_mm)?;
        positive("detector_size_mm[0]", self.detector_size_mm[0])?;
        positive("detector_size_mm[1]", self.detector_size_mm[1])?;
        if self.dim.contains(&0) {
            return Err(GeometryError::NoPixels {
                field: "dim",
                rows: self.dim[0],
                cols: self.dim[1],
            });
        }
        finite_all("isocenter_mm", &self.isocenter_mm)?;
        finite_all("vup", &self.vup)?;
        finite_all("gantry_angle_deg", &[self.gantry_angle_deg])?;
        if let Some(ic) = self.image_center_px {
            finite_all("image_center_px", &ic)?;
        }
        if let Some(n) = self.nrm {
            finite_all("nrm", &n)?;
            if norm(n) == 0.0 {
                return Err(GeometryError::ZeroVector { field: "nrm" });
            }
        }
        let n = self.source_direction();
        if norm(sub(self.vup, scale(n, dot(self.vup, n)))) < 1e-9 {
            return Err(GeometryError::UpAlongNormal {
                field: "vup",
                vup: self.vup,
                normal: n,
            });
        }
        Ok(())
    }
}

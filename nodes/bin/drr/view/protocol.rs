//! What the page and the server say to each other over the WebSocket: JSON requests from the
//! page (checked here, so the render loop only sees sane values), JSON notices back, and the
//! frames as binary messages.
//!
//! A frame is `b"DRRF"`, the header's length (u32, little-endian), the header (JSON, padded
//! with spaces to a multiple of 4 bytes so the pixels can be read as a `Uint16Array` in
//! place), then `rows * cols` pixels, row 0 first: u16 little-endian or u8, mapping the
//! image's `range` linearly onto [0, 65535] or [0, 255]. The page windows them itself, so a
//! window slider needs no new frame.

use drr::brick::Model;
use drr::vocab::Policy;
use serde::{Deserialize, Serialize};

/// Detector sides beyond this are refused: a 4096 x 4096 frame is already 64 MiB of floats.
pub const MAX_DETECTOR_SIDE: usize = 4096;
/// Zoom (detector field of view divided by this) within these bounds.
pub const ZOOM_RANGE: [f64; 2] = [0.05, 50.0];
/// Pose translations beyond this many mm put the volume out of any sensible view.
pub const MAX_TRANSLATION_MM: f64 = 1e5;
/// Requests are small JSON objects; anything larger is not one of ours.
pub const MAX_REQUEST_BYTES: usize = 64 * 1024;

/// Everything a tab's picture depends on. The page sends all of it with every change, so the
/// newest request alone says what to draw and older ones can be dropped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewState {
    /// Gantry angle, degrees (plastimatch's: 0 puts the source on the patient's left).
    pub gantry_deg: f64,
    /// Tilt of the source out of the axial plane, degrees, towards the head (+z).
    pub tilt_deg: f64,
    /// Magnification: the detector's field of view is divided by it.
    pub zoom: f64,
    /// The volume's pose: rotations about world x, y, z (degrees), then a translation (mm).
    pub pose: [f64; 6],
    pub model: Model,
    /// Sample spacing of the marching models, in voxels.
    pub step_voxels: f32,
    /// Output exp(-line integral) instead of the line integral.
    pub exponential: bool,
    /// Indices into the device list of the hello message.
    pub devices: Vec<usize>,
    pub policy: Policy,
    /// Detector pixels (rows, cols).
    pub dim: [usize; 2],
    /// Pixel depth of the frames: 8 or 16.
    pub bits: u8,
}

/// A message from the page.
#[derive(Debug)]
pub enum Request {
    /// Render this view (replaces any of the tab's views not yet rendered); `id` is the
    /// page's number for the request, echoed in the frame.
    View { id: u64, state: ViewState },
    /// Write the last image the tab received: PNG (16-bit, `window` mapped to black..white,
    /// default the image's range) or NPY (float32 values).
    SaveImage {
        format: ImageFormat,
        window: Option<[f64; 2]>,
    },
    /// Write the scene file (RON) that reproduces the last image the tab received.
    SaveScene,
}

/// A message as sent: `{"type": "view", "id": 1, "state": {...}}`,
/// `{"type": "save_image", "format": "png", "window": [0, 4]}`, `{"type": "save_scene"}`.
/// (A plain struct rather than a tagged enum, so errors can name the field's path.)
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Envelope {
    #[serde(rename = "type")]
    kind: Kind,
    id: Option<u64>,
    state: Option<ViewState>,
    format: Option<ImageFormat>,
    window: Option<[f64; 2]>,
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum Kind {
    View,
    SaveImage,
    SaveScene,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Png,
    Npy,
}

/// Parses and checks a message from the page; the error is shown on the page.
pub fn parse(text: &str, device_count: usize) -> Result<Request, String> {
    if text.len() > MAX_REQUEST_BYTES {
        return Err(format!(
            "request of {} bytes: at most {MAX_REQUEST_BYTES}",
            text.len()
        ));
    }
    let mut de = serde_json::Deserializer::from_str(text);
    let m: Envelope = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let at = e.path().to_string();
        let at = if at == "." {
            String::new()
        } else {
            format!("{at}: ")
        };
        format!("bad request: {at}{}", e.inner())
    })?;
    de.end().map_err(|e| format!("bad request: {e}"))?;
    let missing = |field: &str| {
        format!(
            "bad request: a {} message needs `{field}`",
            kind_name(&m.kind)
        )
    };
    let request = match m.kind {
        Kind::View => {
            let id = m.id.ok_or_else(|| missing("id"))?;
            let state = m.state.ok_or_else(|| missing("state"))?;
            state.check(device_count)?;
            Request::View { id, state }
        }
        Kind::SaveImage => {
            let format = m.format.ok_or_else(|| missing("format"))?;
            if let Some([lo, hi]) = m.window {
                if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                    return Err(format!(
                        "window [{lo}, {hi}]: needs two finite values, low below high"
                    ));
                }
            }
            Request::SaveImage {
                format,
                window: m.window,
            }
        }
        Kind::SaveScene => Request::SaveScene,
    };
    Ok(request)
}

fn kind_name(k: &Kind) -> &'static str {
    match k {
        Kind::View => "view",
        Kind::SaveImage => "save_image",
        Kind::SaveScene => "save_scene",
    }
}

impl ViewState {
    /// Every value within what the renderer can use; the message names the field.
    pub fn check(&self, device_count: usize) -> Result<(), String> {
        let finite = |name: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(format!("{name} {v}: must be a finite number"))
            }
        };
        finite("gantry_deg", self.gantry_deg)?;
        finite("tilt_deg", self.tilt_deg)?;
        if self.tilt_deg.abs() > 90.0 {
            return Err(format!("tilt_deg {}: must lie in [-90, 90]", self.tilt_deg));
        }
        finite("zoom", self.zoom)?;
        if !(ZOOM_RANGE[0]..=ZOOM_RANGE[1]).contains(&self.zoom) {
            return Err(format!(
                "zoom {}: must lie in [{}, {}]",
                self.zoom, ZOOM_RANGE[0], ZOOM_RANGE[1]
            ));
        }
        for (k, v) in self.pose.iter().enumerate() {
            finite(&format!("pose[{k}]"), *v)?;
            if k >= 3 && v.abs() > MAX_TRANSLATION_MM {
                return Err(format!(
                    "pose[{k}] {v} mm: translations must lie within {MAX_TRANSLATION_MM} mm"
                ));
            }
        }
        // As `drr render --step` (drr::scene::apply_options checks the same).
        if !(self.step_voxels.is_finite() && self.step_voxels > 0.0 && self.step_voxels <= 100.0) {
            return Err(format!(
                "step_voxels {}: must be greater than 0 and at most 100 voxels",
                self.step_voxels
            ));
        }
        if self.devices.is_empty() {
            return Err("devices: choose at least one device".into());
        }
        for (k, &d) in self.devices.iter().enumerate() {
            if d >= device_count {
                return Err(format!(
                    "devices: {d} is not a device (there are {device_count})"
                ));
            }
            if self.devices[..k].contains(&d) {
                return Err(format!("devices: {d} is listed twice"));
            }
        }
        let [rows, cols] = self.dim;
        if !(1..=MAX_DETECTOR_SIDE).contains(&rows) || !(1..=MAX_DETECTOR_SIDE).contains(&cols) {
            return Err(format!(
                "dim {rows} x {cols}: each side must be 1 to {MAX_DETECTOR_SIDE} pixels"
            ));
        }
        if self.bits != 8 && self.bits != 16 {
            return Err(format!("bits {}: must be 8 or 16", self.bits));
        }
        Ok(())
    }
}

/// A device the page can choose.
#[derive(Clone, Debug, Serialize)]
pub struct DeviceEntry {
    pub index: usize,
    /// `cpu0`, `gpu1`: the label plans and profiles use.
    pub label: String,
    pub name: String,
    pub platform: String,
}

/// A brick of the current plan and the device that holds it.
#[derive(Clone, Debug, Serialize)]
pub struct PartEntry {
    pub device: String,
    pub summary: String,
}

/// A message to the page (JSON text).
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Notice {
    /// The first message a tab gets.
    Hello {
        tab: u64,
        volume: String,
        backend: String,
        devices: Vec<DeviceEntry>,
        initial: ViewState,
        save_dir: String,
    },
    /// The renderer in use: its devices, bricks and weights.
    Plan {
        config: String,
        /// Labels of the devices in the plan, in plan order.
        devices: Vec<String>,
        /// What the bricks were sized by, per device (relative).
        weights: Vec<f64>,
        parts: Vec<PartEntry>,
    },
    /// The renderer is being (re)built, or is ready again.
    Status {
        busy: bool,
        message: String,
    },
    Error {
        id: Option<u64>,
        message: String,
    },
    /// Something the renderer worked around (a device out of memory, lost...).
    Warning {
        message: String,
    },
    Saved {
        path: String,
        what: String,
    },
}

impl Notice {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("notices are plain data")
    }
}

/// One node's time on one device in the frame (from the frame's command records).
#[derive(Clone, Debug, Serialize)]
pub struct Share {
    pub device: String,
    pub node: String,
    pub ms: f64,
    /// Fraction of that device's work in the frame.
    pub share: f64,
}

/// A device's busy time in the frame.
#[derive(Clone, Debug, Serialize)]
pub struct Busy {
    pub device: String,
    pub busy_ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct FrameHeader {
    /// The request this frame answers.
    pub id: u64,
    pub rows: usize,
    pub cols: usize,
    pub bits: u8,
    /// The image values that the pixels 0 and 2^bits - 1 stand for.
    pub range: [f32; 2],
    /// The engine's wall time for the frame.
    pub frame_ms: f64,
    /// The render loop's time for the request: a rebuild if it needed one, the frame, the
    /// read-back and the profile.
    pub render_ms: f64,
    pub gantry_deg: f64,
    pub tilt_deg: f64,
    pub zoom: f64,
    pub shares: Vec<Share>,
    pub busy: Vec<Busy>,
}

/// The binary message of a frame (see the module doc).
pub fn encode_frame(header: &FrameHeader, data: &[f32]) -> Vec<u8> {
    let [lo, hi] = header.range;
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut json = serde_json::to_vec(header).expect("frame headers are plain data");
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    let depth = if header.bits == 16 { 2 } else { 1 };
    let mut out = Vec::with_capacity(8 + json.len() + data.len() * depth);
    out.extend_from_slice(b"DRRF");
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    let top = if header.bits == 16 { 65535.0 } else { 255.0 };
    for &v in data {
        let q = (((v - lo) / span).clamp(0.0, 1.0) * top).round();
        if header.bits == 16 {
            out.extend_from_slice(&(q as u16).to_le_bytes());
        } else {
            out.push(q as u8);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> ViewState {
        ViewState {
            gantry_deg: 0.0,
            tilt_deg: 0.0,
            zoom: 1.0,
            pose: [0.0; 6],
            model: Model::Trilinear,
            step_voxels: 0.5,
            exponential: false,
            devices: vec![0],
            policy: Policy::Auto,
            dim: [64, 64],
            bits: 16,
        }
    }

    fn view_json(edit: impl FnOnce(&mut serde_json::Value)) -> String {
        let mut v = serde_json::json!({"type": "view", "id": 3, "state": state()});
        edit(&mut v["state"]);
        v.to_string()
    }

    #[test]
    fn a_good_view_parses() {
        match parse(&view_json(|_| {}), 1) {
            Ok(Request::View { id: 3, state: s }) => assert_eq!(s, state()),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn bad_requests_name_what_is_wrong() {
        let cases: Vec<(String, &str)> = vec![
            ("{not json".into(), "bad request"),
            (r#"{"type": "fly"}"#.into(), "unknown variant `fly`"),
            (view_json(|s| s["gantry_deg"] = "NaN".into()), "gantry_deg"),
            (
                view_json(|s| s["gantry_deg"] = serde_json::Value::Null),
                "state.gantry_deg: invalid type: null",
            ),
            (r#"{"type": "view", "id": 1}"#.into(), "needs `state`"),
            (
                view_json(|s| s["step_voxels"] = (-1.0).into()),
                "step_voxels -1",
            ),
            (
                view_json(|s| s["dim"] = serde_json::json!([1_000_000, 1_000_000])),
                "dim 1000000 x 1000000",
            ),
            (view_json(|s| s["tilt_deg"] = 91.0.into()), "tilt_deg 91"),
            (view_json(|s| s["zoom"] = 0.0.into()), "zoom 0"),
            (
                view_json(|s| s["devices"] = serde_json::json!([1])),
                "1 is not a device",
            ),
            (
                view_json(|s| s["devices"] = serde_json::json!([])),
                "at least one device",
            ),
            (view_json(|s| s["bits"] = 12.into()), "bits 12"),
            (
                view_json(|s| s["model"] = "Siddon".into()),
                "unknown variant `Siddon`",
            ),
            (
                view_json(|s| s["extra"] = 1.into()),
                "unknown field `extra`",
            ),
            (
                r#"{"type": "save_image", "format": "png", "window": [2, 1]}"#.into(),
                "window [2, 1]",
            ),
            (
                r#"{"type": "save_image", "format": "gif", "window": null}"#.into(),
                "unknown variant `gif`",
            ),
        ];
        for (text, expect) in cases {
            let e = parse(&text, 1).expect_err(&text);
            assert!(e.contains(expect), "{text}: {e}");
        }
    }

    #[test]
    fn frames_carry_their_header_and_pixels() {
        let header = FrameHeader {
            id: 9,
            rows: 1,
            cols: 3,
            bits: 16,
            range: [1.0, 3.0],
            frame_ms: 1.0,
            render_ms: 2.0,
            gantry_deg: 0.0,
            tilt_deg: 0.0,
            zoom: 1.0,
            shares: vec![],
            busy: vec![],
        };
        let bytes = encode_frame(&header, &[1.0, 2.0, 3.0]);
        assert_eq!(&bytes[..4], b"DRRF");
        let len = u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as usize;
        assert_eq!(len % 4, 0);
        let json: serde_json::Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
        assert_eq!(json["id"], 9);
        let px: Vec<u16> = bytes[8 + len..]
            .chunks(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        assert_eq!(px, vec![0, 32768, 65535]);
        let eight = encode_frame(&FrameHeader { bits: 8, ..header }, &[1.0, 2.0, 3.0]);
        assert_eq!(&eight[eight.len() - 3..], &[0, 128, 255]);
    }
}

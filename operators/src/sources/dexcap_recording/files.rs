//! Reading a DexCap recording: the folder scan, the text tables (4x4 pose matrices, 21x3 joint
//! positions, 21x4 joint orientations), the colour JPEG and the 16-bit depth PNG.
//!
//! Everything here runs in `start()` (the first frame) or on the prefetch worker, never in a step,
//! so it may allocate and block on the disk. Every error names the file, and the line for text.

use std::fmt;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use dexflow_schemas::HAND_JOINTS;

use super::ROTATION_TOLERANCE;

/// A file of a recording that could not be used: which file, where in it, and why.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct ReadError {
    pub path: PathBuf,
    /// First and last line of the offending text (equal for one line).
    pub lines: Option<(usize, usize)>,
    pub what: String,
}

impl ReadError {
    fn new(path: &Path, what: impl Into<String>) -> Self {
        Self {
            path: path.to_path_buf(),
            lines: None,
            what: what.into(),
        }
    }
    fn at(path: &Path, line: usize, what: impl Into<String>) -> Self {
        Self {
            path: path.to_path_buf(),
            lines: Some((line, line)),
            what: what.into(),
        }
    }
    fn io(path: &Path, e: &std::io::Error) -> Self {
        if e.kind() == std::io::ErrorKind::NotFound {
            Self::new(path, "missing")
        } else {
            Self::new(path, format!("cannot be read: {e}"))
        }
    }
}

impl fmt::Display for ReadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.lines {
            Some((a, b)) if a == b => write!(f, "{}:{a}: {}", self.path.display(), self.what),
            Some((a, b)) => write!(f, "{}:{a}-{b}: {}", self.path.display(), self.what),
            None => write!(f, "{}: {}", self.path.display(), self.what),
        }
    }
}

/// A position (m) and a unit quaternion x, y, z, w.
pub(super) type PoseValue = ([f64; 3], [f64; 4]);

/// Why a pose matrix is not a rigid transform: the rows at fault (from 0) and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct MatrixFault {
    pub rows: (usize, usize),
    pub what: String,
}

/// One `frame_<i>/` folder of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct FrameDir {
    /// The `i` of `frame_<i>`.
    pub index: u64,
    pub dir: PathBuf,
}

/// Lists the `frame_<i>/` folders of `root` with `first <= i <= last`, in order of `i`.
pub(super) fn scan(
    root: &Path,
    first: Option<u64>,
    last: Option<u64>,
) -> Result<Vec<FrameDir>, String> {
    let shown = root.display();
    let entries = match std::fs::read_dir(root) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(format!("recording folder {shown} does not exist"));
        }
        Err(e) => return Err(format!("recording folder {shown} cannot be read: {e}")),
    };
    let mut frames = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| format!("recording folder {shown} cannot be read: {e}"))?;
        let name = entry.file_name();
        let Some(index) = name
            .to_str()
            .and_then(|n| n.strip_prefix("frame_"))
            .filter(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
            .and_then(|d| d.parse::<u64>().ok())
        else {
            continue;
        };
        // `metadata` follows symbolic links: a linked frame folder counts.
        if std::fs::metadata(entry.path()).is_ok_and(|m| m.is_dir()) {
            frames.push(FrameDir {
                index,
                dir: entry.path(),
            });
        }
    }
    if frames.is_empty() {
        return Err(format!(
            "recording folder {shown} holds no frame_<i>/ folders: not a DexCap recording \
             (expected frame_0/, frame_1/, ... each with color_image.jpg, pose.txt, ...)"
        ));
    }
    frames.sort_by_key(|f| f.index);
    let (lo, hi) = (frames[0].index, frames[frames.len() - 1].index);
    frames.retain(|f| first.is_none_or(|a| f.index >= a) && last.is_none_or(|b| f.index <= b));
    if frames.is_empty() {
        return Err(format!(
            "recording folder {shown} has frames {lo}..={hi}, none in the configured range \
             first_frame {} ..= last_frame {}",
            first.map_or("(first)".into(), |v| v.to_string()),
            last.map_or("(last)".into(), |v| v.to_string()),
        ));
    }
    Ok(frames)
}

/// The file names inside a frame folder.
#[derive(Debug, Clone)]
pub(super) struct FrameFiles {
    /// Chest, left wrist, right wrist pose matrices.
    pub poses: [String; 3],
    /// Whether the glove tables are read.
    pub hands: bool,
}

/// Colour image of a frame.
pub(super) const COLOR_FILE: &str = "color_image.jpg";
/// Depth image of a frame (optional: without it the frame carries no depth).
pub(super) const DEPTH_FILE: &str = "depth_image.png";
/// Glove tables: positions then orientations, left then right.
pub(super) const HAND_FILES: [[&str; 2]; 2] = [
    ["left_hand_joint.txt", "left_hand_joint_ori.txt"],
    ["right_hand_joint.txt", "right_hand_joint_ori.txt"],
];

/// One decoded frame: a slot of the prefetch ring, its buffers allocated once.
#[derive(Debug)]
pub(super) struct Frame {
    /// The `i` of `frame_<i>`.
    pub index: u64,
    /// Chest, left wrist, right wrist: position (m) and unit quaternion x, y, z, w.
    pub poses: [PoseValue; 3],
    /// Left, right glove: joint positions and unit quaternions x, y, z, w.
    pub hands: [Hand; 2],
    /// `width * height * 3` bytes, RGB.
    pub color: Vec<u8>,
    /// `width * height * 2` bytes, u16 millimetres little-endian (valid when `has_depth`).
    pub depth: Vec<u8>,
    pub has_depth: bool,
}

/// One glove frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Hand {
    pub positions: [[f32; 3]; HAND_JOINTS],
    pub orientations: [[f32; 4]; HAND_JOINTS],
}

impl Frame {
    /// A slot for frames of `width` x `height`.
    pub fn with_size(width: u32, height: u32) -> Box<Self> {
        let pixels = width as usize * height as usize;
        let hand = Hand {
            positions: [[0.0; 3]; HAND_JOINTS],
            orientations: [[0.0, 0.0, 0.0, 1.0]; HAND_JOINTS],
        };
        Box::new(Self {
            index: 0,
            poses: [([0.0; 3], [0.0, 0.0, 0.0, 1.0]); 3],
            hands: [hand; 2],
            color: vec![0; pixels * 3],
            depth: vec![0; pixels * 2],
            has_depth: false,
        })
    }
}

/// Reads frame folder `f` into `out`, checking every file against `width` x `height`.
pub(super) fn read_frame(
    f: &FrameDir,
    files: &FrameFiles,
    width: u32,
    height: u32,
    out: &mut Frame,
) -> Result<(), ReadError> {
    out.index = f.index;
    for (dst, name) in out.poses.iter_mut().zip(&files.poses) {
        *dst = read_pose(&f.dir.join(name))?;
    }
    if files.hands {
        for (dst, [pos, ori]) in out.hands.iter_mut().zip(HAND_FILES) {
            read_positions(&f.dir.join(pos), &mut dst.positions)?;
            read_orientations(&f.dir.join(ori), &mut dst.orientations)?;
        }
    }
    read_color(&f.dir.join(COLOR_FILE), width, height, &mut out.color)?;
    out.has_depth = read_depth(&f.dir.join(DEPTH_FILE), width, height, &mut out.depth)?;
    Ok(())
}

/// Parses a whitespace-separated table of exactly `out.len()` rows of `C` finite numbers (what
/// `numpy.savetxt` writes). Blank lines and `#` comments are skipped, as `numpy.loadtxt` does.
/// Returns the line number of each row.
fn parse_table<const C: usize>(
    path: &Path,
    text: &str,
    what: &str,
    out: &mut [[f64; C]],
) -> Result<Vec<usize>, ReadError> {
    let rows = out.len();
    let shape = format!("{rows} rows of {C} numbers ({what})");
    let mut lines = Vec::with_capacity(rows);
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        let data = line.split('#').next().unwrap_or("").trim();
        if data.is_empty() {
            continue;
        }
        if lines.len() == rows {
            return Err(ReadError::at(
                path,
                n,
                format!("more than {rows} rows: expected {shape}"),
            ));
        }
        let row = &mut out[lines.len()];
        let mut count = 0;
        for token in data.split_whitespace() {
            if count < C {
                let v: f64 = token
                    .parse()
                    .map_err(|_| ReadError::at(path, n, format!("`{token}` is not a number")))?;
                if !v.is_finite() {
                    return Err(ReadError::at(
                        path,
                        n,
                        format!("`{token}` is not a finite number"),
                    ));
                }
                row[count] = v;
            }
            count += 1;
        }
        if count != C {
            return Err(ReadError::at(
                path,
                n,
                format!("{count} numbers on the line, expected {C}: expected {shape}"),
            ));
        }
        lines.push(n);
    }
    if lines.len() != rows {
        return Err(ReadError::new(
            path,
            format!("{} rows, expected {shape}", lines.len()),
        ));
    }
    Ok(lines)
}

fn read_text(path: &Path) -> Result<String, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::io(path, &e))?;
    String::from_utf8(bytes).map_err(|_| ReadError::new(path, "is not text"))
}

/// Reads a 4x4 pose matrix and turns it into a position and a unit quaternion x, y, z, w.
pub(super) fn read_pose(path: &Path) -> Result<PoseValue, ReadError> {
    let text = read_text(path)?;
    let mut m = [[0.0; 4]; 4];
    let lines = parse_table(path, &text, "a 4x4 pose matrix", &mut m)?;
    pose_from_matrix(&m).map_err(|f| ReadError {
        path: path.to_path_buf(),
        lines: Some((lines[f.rows.0], lines[f.rows.1])),
        what: f.what,
    })
}

/// Checks that `m` is a rigid transform (orthonormal rotation within [`ROTATION_TOLERANCE`],
/// determinant +1, last row `0 0 0 1`).
pub(super) fn pose_from_matrix(m: &[[f64; 4]; 4]) -> Result<PoseValue, MatrixFault> {
    let fault = |rows, what| Err(MatrixFault { rows, what });
    let last = m[3];
    if last[..3].iter().any(|v| v.abs() > 1e-9) || (last[3] - 1.0).abs() > 1e-9 {
        return fault(
            (3, 3),
            format!(
                "last row is `{} {} {} {}`, expected `0 0 0 1`: not a rigid transform",
                last[0], last[1], last[2], last[3]
            ),
        );
    }
    let r = [
        [m[0][0], m[0][1], m[0][2]],
        [m[1][0], m[1][1], m[1][2]],
        [m[2][0], m[2][1], m[2][2]],
    ];
    // Largest deviation of RᵀR from the identity.
    let mut off = 0.0f64;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            off = off.max((dot - want).abs());
        }
    }
    if off > ROTATION_TOLERANCE {
        return fault(
            (0, 2),
            format!(
                "the rotation (rows 1-3, columns 1-3) is not orthonormal: RᵀR differs from the \
                 identity by {off:.3e} (tolerance {ROTATION_TOLERANCE:e}): not a rigid transform"
            ),
        );
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if det < 0.0 {
        return fault(
            (0, 2),
            format!(
                "the rotation (rows 1-3, columns 1-3) has determinant {det:.6}: a reflection, \
                 not a rigid transform"
            ),
        );
    }
    Ok((
        [m[0][3], m[1][3], m[2][3]],
        super::quaternion_from_rotation(r),
    ))
}

fn read_positions(path: &Path, out: &mut [[f32; 3]; HAND_JOINTS]) -> Result<(), ReadError> {
    let text = read_text(path)?;
    let mut t = [[0.0; 3]; HAND_JOINTS];
    parse_table(path, &text, "21 joints x, y, z", &mut t)?;
    for (dst, src) in out.iter_mut().zip(&t) {
        *dst = src.map(|v| v as f32);
    }
    Ok(())
}

fn read_orientations(path: &Path, out: &mut [[f32; 4]; HAND_JOINTS]) -> Result<(), ReadError> {
    let text = read_text(path)?;
    let mut t = [[0.0; 4]; HAND_JOINTS];
    let lines = parse_table(path, &text, "21 joint quaternions x, y, z, w", &mut t)?;
    for ((dst, src), line) in out.iter_mut().zip(&t).zip(lines) {
        let q = crate::validate::unit_quaternion(*src).map_err(|_| {
            let n = src.iter().map(|v| v * v).sum::<f64>().sqrt();
            ReadError::at(
                path,
                line,
                format!(
                    "quaternion norm {n:.4} is not 1 (tolerance {})",
                    crate::validate::QUATERNION_TOLERANCE
                ),
            )
        })?;
        *dst = q.map(|v| v as f32);
    }
    Ok(())
}

/// Decodes the colour JPEG into `out` (`width * height * 3` bytes, RGB).
fn read_color(path: &Path, width: u32, height: u32, out: &mut [u8]) -> Result<(), ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::io(path, &e))?;
    let mut decoder = jpeg_decoder::Decoder::new(bytes.as_slice());
    decoder
        .read_info()
        .map_err(|e| ReadError::new(path, format!("is not a readable JPEG: {e}")))?;
    let info = decoder
        .info()
        .ok_or_else(|| ReadError::new(path, "is not a readable JPEG: no frame header"))?;
    check_size(
        path,
        u32::from(info.width),
        u32::from(info.height),
        width,
        height,
    )?;
    let pixels = decoder
        .decode()
        .map_err(|e| ReadError::new(path, format!("is a corrupt JPEG: {e}")))?;
    let n = width as usize * height as usize;
    match info.pixel_format {
        jpeg_decoder::PixelFormat::RGB24 if pixels.len() >= n * 3 => {
            out.copy_from_slice(&pixels[..n * 3]);
        }
        jpeg_decoder::PixelFormat::L8 if pixels.len() >= n => {
            for (rgb, &l) in out.chunks_exact_mut(3).zip(&pixels) {
                rgb.fill(l);
            }
        }
        jpeg_decoder::PixelFormat::RGB24 | jpeg_decoder::PixelFormat::L8 => {
            return Err(ReadError::new(path, "is a corrupt JPEG: too few pixels"));
        }
        other => {
            return Err(ReadError::new(
                path,
                format!("has pixel format {other:?}, expected 8-bit RGB (or greyscale)"),
            ));
        }
    }
    Ok(())
}

/// Decodes the depth PNG into `out` (`width * height * 2` bytes, u16 little-endian). Returns
/// `false` when the frame has no depth image.
fn read_depth(path: &Path, width: u32, height: u32, out: &mut [u8]) -> Result<bool, ReadError> {
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(ReadError::io(path, &e)),
    };
    let mut reader = png::Decoder::new(BufReader::new(file))
        .read_info()
        .map_err(|e| ReadError::new(path, format!("is not a readable PNG: {e}")))?;
    let info = reader.info();
    let (w, h) = (info.width, info.height);
    let (color, depth) = (info.color_type, info.bit_depth);
    check_size(path, w, h, width, height)?;
    if color != png::ColorType::Grayscale || depth != png::BitDepth::Sixteen {
        return Err(ReadError::new(
            path,
            format!(
                "is {}-bit {color:?}, expected 16-bit greyscale (uint16 millimetres)",
                depth as u8
            ),
        ));
    }
    reader
        .next_frame(out)
        .map_err(|e| ReadError::new(path, format!("is a corrupt or truncated PNG: {e}")))?;
    // PNG stores 16-bit samples big-endian; the frame carries them little-endian.
    for px in out.chunks_exact_mut(2) {
        px.swap(0, 1);
    }
    Ok(true)
}

fn check_size(path: &Path, w: u32, h: u32, width: u32, height: u32) -> Result<(), ReadError> {
    if (w, h) != (width, height) {
        return Err(ReadError::new(
            path,
            format!("is {w}x{h}, expected {width}x{height} (config width and height)"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table<const C: usize>(text: &str, rows: usize) -> Result<Vec<[f64; C]>, String> {
        let mut out = vec![[0.0; C]; rows];
        parse_table(Path::new("t.txt"), text, "test", &mut out)
            .map(|_| out)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn tables_are_parsed_with_numpy_formatting_and_blank_lines() {
        let t = table::<2>("1.000000000000000000e+00 -2.5e-01\n\n# note\n3 4\r\n", 2).unwrap();
        assert_eq!(t, vec![[1.0, -0.25], [3.0, 4.0]]);
    }

    #[test]
    fn table_errors_name_the_line() {
        assert_eq!(
            table::<2>("1 2\n3\n", 2).unwrap_err(),
            "t.txt:2: 1 numbers on the line, expected 2: expected 2 rows of 2 numbers (test)"
        );
        assert_eq!(
            table::<2>("1 2\n3 x\n", 2).unwrap_err(),
            "t.txt:2: `x` is not a number"
        );
        assert_eq!(
            table::<2>("1 nan\n3 4\n", 2).unwrap_err(),
            "t.txt:1: `nan` is not a finite number"
        );
        assert_eq!(
            table::<2>("1 2\n3 4\n5 6\n", 2).unwrap_err(),
            "t.txt:3: more than 2 rows: expected 2 rows of 2 numbers (test)"
        );
        assert_eq!(
            table::<2>("1 2\n", 2).unwrap_err(),
            "t.txt: 1 rows, expected 2 rows of 2 numbers (test)"
        );
        assert!(
            table::<2>("1 2 3\n4 5\n", 2)
                .unwrap_err()
                .starts_with("t.txt:1: 3 numbers")
        );
    }

    #[test]
    fn non_rigid_matrices_are_refused() {
        let mut m = [
            [1.0, 0.0, 0.0, 0.5],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        assert_eq!(
            pose_from_matrix(&m).unwrap(),
            ([0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
        );
        m[3][3] = 2.0;
        assert_eq!(pose_from_matrix(&m).unwrap_err().rows, (3, 3));
        m[3][3] = 1.0;
        m[1][1] = -1.0;
        let e = pose_from_matrix(&m).unwrap_err();
        assert!(e.what.contains("reflection"), "{}", e.what);
        m[1][1] = 1.1;
        let e = pose_from_matrix(&m).unwrap_err();
        assert!(e.what.contains("not orthonormal"), "{}", e.what);
    }
}

//! The compact binary frame encoding (version 1), all little-endian.
//!
//! | offset | size | field |
//! |-------:|-----:|-------|
//! | 0 | 4 | magic `b"DXTF"` |
//! | 4 | 1 | version, `1` |
//! | 5 | 1 | flags (below) |
//! | 6 | 2 | reserved, must be `0` |
//! | 8 | 8 | `seq`, `u64` |
//! | 16 | 8 | capture time in seconds, `f64` |
//! | 24 | M | head pose |
//! | 24 + M | H | left hand, if flag bit 0 |
//! | ... | H | right hand, if flag bit 1 |
//!
//! Flags: bit 0 left hand present, bit 1 right hand present, bit 2 left
//! hand carries forearm joints, bit 3 right hand carries forearm joints,
//! bit 4 matrices are full 16-float; bits 5-7 must be zero, and a forearm
//! bit needs its hand bit.
//!
//! A matrix is `f32`s, column-major: with bit 4 clear, 12 floats (M = 48
//! bytes: each column's first three rows, the last row `[0, 0, 0, 1]`
//! implied); with bit 4 set, all 16 (M = 64 bytes).
//!
//! A hand is its world wrist pose, then the 24 wrist-local finger joints
//! (`JOINT_NAMES[1..]`), then, if its forearm bit is set, the two forearm
//! joints: H = 25 M or 27 M. The wrist's own wrist-local joint (the
//! identity) is not sent.
//!
//! Sizes with 12-float matrices: no hands 72 bytes, one hand 1272, two
//! hands 2472. The decoder checks magic, version, flags and the exact
//! length before reading anything, so any byte string decodes to a frame or
//! a [`FrameError`], never a panic. Values are not judged here (NaN, bad
//! rotations): that is the validator's job.

use nalgebra::Matrix4;

use super::error::FrameError;
use super::frame::{Hand, Side, TrackingFrame, FOREARM_JOINT_COUNT, HAND_JOINT_COUNT};

/// The four magic bytes every binary frame starts with.
pub const MAGIC: [u8; 4] = *b"DXTF";
/// The binary format version this build writes and reads.
pub const VERSION: u8 = 1;
/// Header length in bytes (magic to capture time).
pub const HEADER_LEN: usize = 24;

const FLAG_LEFT: u8 = 1 << 0;
const FLAG_RIGHT: u8 = 1 << 1;
const FLAG_LEFT_FOREARM: u8 = 1 << 2;
const FLAG_RIGHT_FOREARM: u8 = 1 << 3;
const FLAG_FULL: u8 = 1 << 4;
const FLAG_KNOWN: u8 = 0b1_1111;

/// How matrices are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MatrixFormat {
    /// 12 floats (the top three rows); the last row is implied `[0,0,0,1]`.
    #[default]
    Affine12,
    /// All 16 floats.
    Full16,
}

impl MatrixFormat {
    /// Bytes per matrix.
    pub fn matrix_len(self) -> usize {
        match self {
            MatrixFormat::Affine12 => 48,
            MatrixFormat::Full16 => 64,
        }
    }
}

fn hand_matrices(h: &Hand) -> usize {
    HAND_JOINT_COUNT + h.forearm.map_or(0, |_| FOREARM_JOINT_COUNT)
}

/// Encoded length of `frame` in `format`.
pub fn encoded_len(frame: &TrackingFrame, format: MatrixFormat) -> usize {
    let mats = 1
        + frame.left.as_ref().map_or(0, hand_matrices)
        + frame.right.as_ref().map_or(0, hand_matrices);
    HEADER_LEN + mats * format.matrix_len()
}

fn put_matrix(out: &mut Vec<u8>, m: &Matrix4<f32>, format: MatrixFormat) {
    for (i, x) in m.as_slice().iter().enumerate() {
        if format == MatrixFormat::Full16 || i % 4 != 3 {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
}

/// Append the encoding of `frame` to `out`.
pub fn encode_into(frame: &TrackingFrame, format: MatrixFormat, out: &mut Vec<u8>) {
    let mut flags = 0u8;
    if let Some(h) = &frame.left {
        flags |= FLAG_LEFT
            | if h.forearm.is_some() {
                FLAG_LEFT_FOREARM
            } else {
                0
            };
    }
    if let Some(h) = &frame.right {
        flags |= FLAG_RIGHT
            | if h.forearm.is_some() {
                FLAG_RIGHT_FOREARM
            } else {
                0
            };
    }
    if format == MatrixFormat::Full16 {
        flags |= FLAG_FULL;
    }
    out.reserve(encoded_len(frame, format));
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(flags);
    out.extend_from_slice(&[0, 0]);
    out.extend_from_slice(&frame.seq.to_le_bytes());
    out.extend_from_slice(&frame.capture_time_s.to_le_bytes());
    put_matrix(out, &frame.head, format);
    for side in Side::BOTH {
        if let Some(h) = frame.hand(side) {
            put_matrix(out, &h.wrist, format);
            for j in &h.joints[1..] {
                put_matrix(out, j, format);
            }
            if let Some(fa) = &h.forearm {
                for j in fa {
                    put_matrix(out, j, format);
                }
            }
        }
    }
}

/// Encode `frame` into a new buffer.
pub fn encode(frame: &TrackingFrame, format: MatrixFormat) -> Vec<u8> {
    let mut out = Vec::new();
    encode_into(frame, format, &mut out);
    out
}

/// Reads matrices from a buffer whose length was checked up front.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    format: MatrixFormat,
}

impl Reader<'_> {
    fn f32(&mut self) -> f32 {
        let mut b = [0u8; 4];
        if let Some(s) = self.buf.get(self.pos..self.pos + 4) {
            b.copy_from_slice(s);
        }
        self.pos += 4;
        f32::from_le_bytes(b)
    }

    fn matrix(&mut self) -> Matrix4<f32> {
        let mut m = [0f32; 16];
        for (i, slot) in m.iter_mut().enumerate() {
            *slot = if self.format == MatrixFormat::Affine12 && i % 4 == 3 {
                if i == 15 {
                    1.0
                } else {
                    0.0
                }
            } else {
                self.f32()
            };
        }
        Matrix4::from_column_slice(&m)
    }

    fn hand(&mut self, forearm: bool) -> Hand {
        let wrist = self.matrix();
        let fingers: [Matrix4<f32>; HAND_JOINT_COUNT - 1] = std::array::from_fn(|_| self.matrix());
        let mut h = Hand::new(wrist, fingers);
        if forearm {
            h.forearm = Some([self.matrix(), self.matrix()]);
        }
        h
    }
}

/// Decode one binary frame; the buffer must hold exactly one frame.
pub fn decode(buf: &[u8]) -> Result<TrackingFrame, FrameError> {
    if buf.len() < HEADER_LEN {
        return Err(FrameError::Truncated {
            need: HEADER_LEN,
            got: buf.len(),
        });
    }
    let mut magic = [0u8; 4];
    magic.copy_from_slice(&buf[0..4]);
    if magic != MAGIC {
        return Err(FrameError::BadMagic(magic));
    }
    if buf[4] != VERSION {
        return Err(FrameError::UnsupportedVersion(buf[4]));
    }
    let flags = buf[5];
    let forearm_without_hand = (flags & FLAG_LEFT_FOREARM != 0 && flags & FLAG_LEFT == 0)
        || (flags & FLAG_RIGHT_FOREARM != 0 && flags & FLAG_RIGHT == 0);
    if flags & !FLAG_KNOWN != 0 || buf[6] != 0 || buf[7] != 0 || forearm_without_hand {
        return Err(FrameError::BadFlags(flags));
    }
    let format = if flags & FLAG_FULL != 0 {
        MatrixFormat::Full16
    } else {
        MatrixFormat::Affine12
    };
    let hand_mats = |present: u8, forearm: u8| match (flags & present != 0, flags & forearm != 0) {
        (false, _) => 0,
        (true, false) => HAND_JOINT_COUNT,
        (true, true) => HAND_JOINT_COUNT + FOREARM_JOINT_COUNT,
    };
    let mats =
        1 + hand_mats(FLAG_LEFT, FLAG_LEFT_FOREARM) + hand_mats(FLAG_RIGHT, FLAG_RIGHT_FOREARM);
    let need = HEADER_LEN + mats * format.matrix_len();
    if buf.len() < need {
        return Err(FrameError::Truncated {
            need,
            got: buf.len(),
        });
    }
    if buf.len() > need {
        return Err(FrameError::TrailingBytes(buf.len() - need));
    }
    let mut seq = [0u8; 8];
    seq.copy_from_slice(&buf[8..16]);
    let mut t = [0u8; 8];
    t.copy_from_slice(&buf[16..24]);
    let mut r = Reader {
        buf,
        pos: HEADER_LEN,
        format,
    };
    let head = r.matrix();
    let left = (flags & FLAG_LEFT != 0).then(|| r.hand(flags & FLAG_LEFT_FOREARM != 0));
    let right = (flags & FLAG_RIGHT != 0).then(|| r.hand(flags & FLAG_RIGHT_FOREARM != 0));
    Ok(TrackingFrame {
        seq: u64::from_le_bytes(seq),
        capture_time_s: f64::from_le_bytes(t),
        head,
        left,
        right,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_match_the_table() {
        let mut f = TrackingFrame::empty(1, 2.0);
        assert_eq!(encode(&f, MatrixFormat::Affine12).len(), 72);
        f.left = Some(Hand::new(Matrix4::identity(), [Matrix4::identity(); 24]));
        assert_eq!(encode(&f, MatrixFormat::Affine12).len(), 1272);
        f.right = f.left.clone();
        assert_eq!(encode(&f, MatrixFormat::Affine12).len(), 2472);
        assert_eq!(
            encode(&f, MatrixFormat::Full16).len(),
            encoded_len(&f, MatrixFormat::Full16)
        );
    }

    #[test]
    fn header_checks() {
        let f = TrackingFrame::empty(9, 0.5);
        let good = encode(&f, MatrixFormat::Affine12);
        assert_eq!(decode(&good), Ok(f));
        let mut b = good.clone();
        b[4] = 2;
        assert_eq!(decode(&b), Err(FrameError::UnsupportedVersion(2)));
        let mut b = good.clone();
        b[5] = FLAG_LEFT_FOREARM;
        assert_eq!(decode(&b), Err(FrameError::BadFlags(FLAG_LEFT_FOREARM)));
        let mut b = good.clone();
        b[0] = b'X';
        assert!(matches!(decode(&b), Err(FrameError::BadMagic(_))));
        assert_eq!(
            decode(&good[..good.len() - 1]),
            Err(FrameError::Truncated { need: 72, got: 71 })
        );
        let mut b = good;
        b.push(0);
        assert_eq!(decode(&b), Err(FrameError::TrailingBytes(1)));
    }
}

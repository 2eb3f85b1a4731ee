//! Raw PNG access: decoded samples with their bit depth and channel count, and deterministic
//! 8/16-bit writers. Every format reader in [`crate::data`] goes through here, so bit depth and
//! channel checks are made in one place.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ColorType, ExtendedColorType, ImageEncoder};

use super::error::{DataError, Result};

/// A decoded PNG: `width × height × channels` samples, interleaved (HWC), row-major, each
/// widened to `u16` (8-bit files keep their 0..=255 values).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawPng {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// 1 (grey), 2 (grey+alpha), 3 (RGB) or 4 (RGBA).
    pub channels: usize,
    /// 8 or 16.
    pub bit_depth: u8,
    /// Interleaved samples, `height·width·channels` of them.
    pub samples: Vec<u16>,
}

/// Reads any 8- or 16-bit PNG (`what` says what it is for, for the "missing" message).
pub fn read_png(path: &Path, what: &str) -> Result<RawPng> {
    let reader = image::ImageReader::open(path).map_err(|e| DataError::io(path, what, e))?;
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::IoError(io) => DataError::io(path, what, io),
        other => DataError::Png {
            path: path.to_path_buf(),
            message: other.to_string(),
        },
    })?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let (channels, bit_depth, samples): (usize, u8, Vec<u16>) = match img.color() {
        ColorType::L8 => (1, 8, widen(img.into_luma8().into_raw())),
        ColorType::La8 => (2, 8, widen(img.into_luma_alpha8().into_raw())),
        ColorType::Rgb8 => (3, 8, widen(img.into_rgb8().into_raw())),
        ColorType::Rgba8 => (4, 8, widen(img.into_rgba8().into_raw())),
        ColorType::L16 => (1, 16, img.into_luma16().into_raw()),
        ColorType::La16 => (2, 16, img.into_luma_alpha16().into_raw()),
        ColorType::Rgb16 => (3, 16, img.into_rgb16().into_raw()),
        ColorType::Rgba16 => (4, 16, img.into_rgba16().into_raw()),
        other => {
            return Err(DataError::Png {
                path: path.to_path_buf(),
                message: format!("unsupported colour type {other:?}"),
            });
        }
    };
    Ok(RawPng {
        width,
        height,
        channels,
        bit_depth,
        samples,
    })
}

fn widen(v: Vec<u8>) -> Vec<u16> {
    v.into_iter().map(u16::from).collect()
}

impl RawPng {
    /// Fails with [`DataError::Channels`] unless the file has `n` channels.
    pub fn expect_channels(&self, path: &Path, n: usize, name: &str) -> Result<()> {
        if self.channels != n {
            return Err(DataError::Channels {
                path: path.to_path_buf(),
                expected: format!("{n} ({name})"),
                found: self.channels,
            });
        }
        Ok(())
    }

    /// Fails with [`DataError::BitDepth`] unless the file is 16-bit.
    pub fn expect_16bit(&self, path: &Path) -> Result<()> {
        if self.bit_depth != 16 {
            return Err(DataError::BitDepth {
                path: path.to_path_buf(),
                expected: "16-bit".into(),
                found: self.bit_depth,
            });
        }
        Ok(())
    }
}

fn colour_type(channels: usize, sixteen: bool) -> Option<ExtendedColorType> {
    Some(match (channels, sixteen) {
        (1, false) => ExtendedColorType::L8,
        (3, false) => ExtendedColorType::Rgb8,
        (4, false) => ExtendedColorType::Rgba8,
        (1, true) => ExtendedColorType::L16,
        (3, true) => ExtendedColorType::Rgb16,
        (4, true) => ExtendedColorType::Rgba16,
        _ => return None,
    })
}

fn encode(path: &Path, bytes: &[u8], w: usize, h: usize, ct: ExtendedColorType) -> Result<()> {
    if let Some(parent) = path.parent()
        && !parent.as_os_str().is_empty()
    {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, "output folder", e))?;
    }
    let file = File::create(path).map_err(|e| DataError::io(path, "output file", e))?;
    let mut out = BufWriter::new(file);
    // Fixed compression and filter: the same samples always give the same bytes.
    let enc = PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive);
    enc.write_image(bytes, w as u32, h as u32, ct)
        .map_err(|e| DataError::Png {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    out.flush()
        .map_err(|e| DataError::io(path, "output file", e))
}

fn check_len(path: &Path, len: usize, w: usize, h: usize, c: usize) -> Result<()> {
    if len != w * h * c || w == 0 || h == 0 {
        return Err(DataError::invalid(
            path,
            format!("{len} samples for a {w}x{h}x{c} PNG"),
        ));
    }
    Ok(())
}

/// Writes an 8-bit PNG with 1, 3 or 4 interleaved channels (creates parent folders).
pub fn write_png_u8(path: &Path, w: usize, h: usize, channels: usize, data: &[u8]) -> Result<()> {
    check_len(path, data.len(), w, h, channels)?;
    let ct = colour_type(channels, false)
        .ok_or_else(|| DataError::invalid(path, format!("cannot write {channels} channels")))?;
    encode(path, data, w, h, ct)
}

/// Writes a 16-bit PNG with 1, 3 or 4 interleaved channels (creates parent folders).
pub fn write_png_u16(path: &Path, w: usize, h: usize, channels: usize, data: &[u16]) -> Result<()> {
    check_len(path, data.len(), w, h, channels)?;
    let ct = colour_type(channels, true)
        .ok_or_else(|| DataError::invalid(path, format!("cannot write {channels} channels")))?;
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_ne_bytes()).collect();
    encode(path, &bytes, w, h, ct)
}

//! KITTI 2015 `obj_map` PNGs: one channel of instance ids, 0 = background, 8- or 16-bit.

use std::path::Path;

use crate::data::error::{DataError, Result};
use crate::data::png_io::{read_png, write_png_u8, write_png_u16};

/// Instance ids per pixel (0 = background / static scene), row-major `H·W`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ObjMap {
    /// Width W.
    pub width: usize,
    /// Height H.
    pub height: usize,
    /// Instance id of each pixel.
    pub ids: Vec<u16>,
}

impl ObjMap {
    /// A `w × h` map of `u32` labels (a segmentation), each clamped to the PNG's 16 bits.
    pub fn from_labels(labels: &[u32], w: usize, h: usize) -> ObjMap {
        ObjMap {
            width: w,
            height: h,
            ids: labels
                .iter()
                .map(|&l| l.min(u32::from(u16::MAX)) as u16)
                .collect(),
        }
    }

    /// The ids resized to `w × h` by nearest neighbour ([`crate::data::image::resize_nearest`]),
    /// as `u32`.
    pub fn resize_ids_nearest(&self, w: usize, h: usize) -> Vec<u32> {
        let ids: Vec<u32> = self.ids.iter().map(|&i| u32::from(i)).collect();
        crate::data::image::resize_nearest(&ids, self.width, self.height, w, h)
    }

    /// The distinct non-zero ids, ascending.
    pub fn instance_ids(&self) -> Vec<u16> {
        let mut ids: Vec<u16> = self.ids.iter().copied().filter(|&i| i > 0).collect();
        ids.sort_unstable();
        ids.dedup();
        ids
    }

    /// Binary mask `S^(i)` of instance `id`, row-major.
    pub fn mask(&self, id: u16) -> Vec<bool> {
        self.ids.iter().map(|&i| i == id).collect()
    }
}

/// Reads an 8- or 16-bit single-channel instance map. Errors: missing, not 1 channel.
pub fn read_obj_map_png(path: impl AsRef<Path>) -> Result<ObjMap> {
    let path = path.as_ref();
    let raw = read_png(path, "KITTI obj_map PNG")?;
    raw.expect_channels(path, 1, "instance ids")?;
    Ok(ObjMap {
        width: raw.width,
        height: raw.height,
        ids: raw.samples,
    })
}

/// Writes an instance map: 8-bit when every id is ≤ 255 (as KITTI's files), else 16-bit.
pub fn write_obj_map_png(path: impl AsRef<Path>, map: &ObjMap) -> Result<()> {
    let path = path.as_ref();
    if map.ids.len() != map.width * map.height {
        return Err(DataError::invalid(
            path,
            format!(
                "ObjMap {}x{} has {} ids",
                map.width,
                map.height,
                map.ids.len()
            ),
        ));
    }
    if map.ids.iter().all(|&i| i <= 255) {
        let bytes: Vec<u8> = map.ids.iter().map(|&i| i as u8).collect();
        write_png_u8(path, map.width, map.height, 1, &bytes)
    } else {
        write_png_u16(path, map.width, map.height, 1, &map.ids)
    }
}

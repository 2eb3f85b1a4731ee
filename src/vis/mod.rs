//! Pictures: optical flow in the Middlebury colour-wheel coding, disparity and depth through
//! perceptual colour maps, KITTI-style flow error maps, masks over images, side-by-side
//! panels, lines and arrows, labels and titles ([`text`]) and line plots ([`plot`]), both drawn
//! by `plotters` with the font the crate carries (DejaVu Sans, `assets/fonts/`).
//!
//! Everything renders into [`crate::data::ImageF32`] (planar RGB in [0, 1]) and saves as an
//! 8-bit PNG with [`crate::data::ImageF32::save_png`].

pub mod colormap;
pub mod draw;
pub mod error_map;
pub mod flow_color;
pub mod panel;
pub mod plot;
pub mod text;

pub use colormap::{Colormap, colorize, depth_to_image, disparity_to_image};
pub use draw::{INSTANCE_COLOURS, draw_arrow, draw_line};
pub use error_map::{abs_error_image, flow_error_image};
pub use flow_color::{flow_to_image, flow_uv_to_image, save_flow_png};
pub use panel::{grid, hstack, overlay_mask, vstack};
pub use plot::{Panel, PlotOptions, Series, YScale, line_plot, line_plot_with, save_panels};
pub use text::{titled, upscale_nearest};

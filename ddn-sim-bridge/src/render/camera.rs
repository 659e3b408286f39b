//! The camera's settings (AI2-THOR's, as DDN sets them).

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};

/// The camera's settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Vertical field of view in degrees.
    pub vfov_deg: f32,
    /// Eye height above the floor in metres.
    pub eye_height_m: f32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 300,
            height: 300,
            vfov_deg: 90.0,
            eye_height_m: 1.576,
        }
    }
}

impl CameraConfig {
    /// A camera of `width`×`height` with DDN's other settings.
    pub fn with_size(width: u32, height: u32) -> Self {
        CameraConfig {
            width,
            height,
            ..CameraConfig::default()
        }
    }

    /// Checks the settings.
    pub fn check(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(SimError::Config(format!(
                "image size {}x{} must be within 1..=4096 on each side",
                self.width, self.height
            )));
        }
        if !(10.0..=170.0).contains(&self.vfov_deg) {
            return Err(SimError::Config(format!(
                "vertical field of view {}° must be within 10..=170",
                self.vfov_deg
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_config_is_checked() {
        assert!(CameraConfig::with_size(0, 10).check().is_err());
        assert!(
            CameraConfig {
                vfov_deg: 200.0,
                ..CameraConfig::default()
            }
            .check()
            .is_err()
        );
        assert!(CameraConfig::default().check().is_ok());
    }
}

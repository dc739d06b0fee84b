//! Colour conventions of the formats, in one place so every reader agrees: 8-bit channels are
//! kept as they are, float channels are fractions of full intensity (0..1), 16-bit channels are
//! scaled down, and PCL packs a point's colour as `0x00RRGGBB` into the bits of one 4-byte
//! field.

use super::bytes::Scalar;

/// Factor that brings a channel stored as `ty` to the 0..255 range.
pub(crate) fn scale_of(ty: Scalar) -> f64 {
    match ty {
        Scalar::F32 | Scalar::F64 => 255.0,
        Scalar::U16 | Scalar::I16 => 255.0 / 65535.0,
        _ => 1.0,
    }
}

/// One channel, scaled, rounded and clamped to 0..255 (NaN becomes 0).
pub(crate) fn channel(value: f64, scale: f64) -> u8 {
    // `as` saturates and maps NaN to 0, so no input panics.
    (value * scale).round().clamp(0.0, 255.0) as u8
}

/// PCL's packed colour: red in bits 16..24, green in 8..16, blue in 0..8 (alpha ignored).
pub(crate) fn unpack_rgb(bits: u32) -> [u8; 3] {
    [(bits >> 16) as u8, (bits >> 8) as u8, bits as u8]
}

/// The inverse of [`unpack_rgb`], with the top (alpha) byte zero as PCL's `rgb` field has it.
pub(crate) fn pack_rgb(c: [u8; 3]) -> u32 {
    (c[0] as u32) << 16 | (c[1] as u32) << 8 | c[2] as u32
}

/// Text files name no type: channels are taken as fractions when every value lies in 0..1 and
/// one is not a whole number (Open3D's and CloudCompare's float colours), else as 0..255.
pub(crate) fn from_text_values(raw: &[[f64; 3]]) -> Vec<[u8; 3]> {
    let all = || raw.iter().flatten();
    let fractions = all().all(|v| (0.0..=1.0).contains(v)) && all().any(|v| v.fract() != 0.0);
    let scale = if fractions { 255.0 } else { 1.0 };
    raw.iter().map(|c| c.map(|v| channel(v, scale))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_packing_and_text_guess() {
        assert_eq!(channel(1.0, scale_of(Scalar::F32)), 255);
        assert_eq!(channel(0.5, scale_of(Scalar::F64)), 128);
        assert_eq!(channel(65535.0, scale_of(Scalar::U16)), 255);
        assert_eq!(channel(300.0, 1.0), 255);
        assert_eq!(channel(-3.0, 1.0), 0);
        assert_eq!(channel(f64::NAN, 1.0), 0);
        assert_eq!(unpack_rgb(0xFF12_3456), [0x12, 0x34, 0x56]);
        assert_eq!(pack_rgb([0x12, 0x34, 0x56]), 0x0012_3456);
        assert_eq!(from_text_values(&[[0.0, 0.5, 1.0]]), vec![[0, 128, 255]]);
        assert_eq!(
            from_text_values(&[[0.0, 1.0, 1.0], [2.0, 255.0, 9.0]]),
            vec![[0, 1, 1], [2, 255, 9]]
        );
    }
}

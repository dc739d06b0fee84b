//! One naming convention, shared by PLY, PCD and text files, for the fields that hold
//! positions, normals, intensity and colours, so a file read in one format and written in
//! another keeps its attributes under names the other readers know.

const X: &[&str] = &["x"];
const Y: &[&str] = &["y"];
const Z: &[&str] = &["z"];
const NX: &[&str] = &["nx", "normal_x"];
const NY: &[&str] = &["ny", "normal_y"];
const NZ: &[&str] = &["nz", "normal_z"];
const INTENSITY: &[&str] = &["intensity", "scalar_intensity", "reflectance", "i"];
const RED: &[&str] = &["red", "r", "diffuse_red"];
const GREEN: &[&str] = &["green", "g", "diffuse_green"];
const BLUE: &[&str] = &["blue", "b", "diffuse_blue"];
/// PCL's one field holding the whole colour, packed.
const PACKED_RGB: &[&str] = &["rgb", "rgba"];

/// Field positions of the attributes superreg reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Columns {
    pub xyz: [usize; 3],
    pub normals: Option<[usize; 3]>,
    pub intensity: Option<usize>,
    /// Separate red, green and blue channels.
    pub colors: Option<[usize; 3]>,
    /// One field packing the colour as `0x00RRGGBB` (PCD's `rgb` / `rgba`).
    pub packed_rgb: Option<usize>,
}

impl Columns {
    /// Looks the attributes up among field names (case-insensitive); `None` marks a field that
    /// cannot hold a value (a PLY list). Returns `None` without all of x, y and z.
    pub fn find(names: &[Option<&str>]) -> Option<Columns> {
        let lower: Vec<Option<String>> = names.iter().map(|n| n.map(str::to_ascii_lowercase)).collect();
        let find = |cands: &[&str]| {
            lower
                .iter()
                .position(|n| n.as_deref().is_some_and(|n| cands.contains(&n)))
        };
        let triple = |a, b, c| Some([find(a)?, find(b)?, find(c)?]);
        Some(Columns {
            xyz: triple(X, Y, Z)?,
            normals: triple(NX, NY, NZ),
            intensity: find(INTENSITY),
            colors: triple(RED, GREEN, BLUE),
            packed_rgb: find(PACKED_RGB),
        })
    }

    /// Positions in the first three fields and nothing else (a text file without a header).
    pub fn first_three() -> Columns {
        Columns {
            xyz: [0, 1, 2],
            normals: None,
            intensity: None,
            colors: None,
            packed_rgb: None,
        }
    }

    /// One past the highest field used.
    pub fn width(&self) -> usize {
        1 + self
            .xyz
            .iter()
            .chain(self.normals.iter().flatten())
            .chain(self.intensity.iter())
            .chain(self.colors.iter().flatten())
            .chain(self.packed_rgb.iter())
            .max()
            .copied()
            .unwrap_or(2)
    }
}

#[cfg(test)]
mod tests {
    use super::Columns;

    #[test]
    fn finds_fields_by_any_alias() {
        let c = Columns::find(&[
            Some("id"),
            Some("X"),
            Some("y"),
            Some("z"),
            Some("normal_x"),
            Some("ny"),
            Some("NZ"),
            Some("reflectance"),
        ])
        .unwrap();
        assert_eq!(c.xyz, [1, 2, 3]);
        assert_eq!(c.normals, Some([4, 5, 6]));
        assert_eq!(c.intensity, Some(7));
        assert_eq!(c.width(), 8);
        assert_eq!((c.colors, c.packed_rgb), (None, None));
        let c = Columns::find(&[
            Some("x"),
            Some("y"),
            Some("z"),
            Some("diffuse_red"),
            Some("G"),
            Some("blue"),
        ])
        .unwrap();
        assert_eq!(c.colors, Some([3, 4, 5]));
        let c = Columns::find(&[Some("x"), Some("y"), Some("z"), Some("rgb")]).unwrap();
        assert_eq!((c.colors, c.packed_rgb, c.width()), (None, Some(3), 4));
        assert!(Columns::find(&[Some("x"), None, Some("z")]).is_none());
    }
}

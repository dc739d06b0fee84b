//! One naming convention, shared by PLY, PCD and text files, for the fields that hold
//! positions, normals and intensity.

const X: &[&str] = &["x"];
const Y: &[&str] = &["y"];
const Z: &[&str] = &["z"];
const NX: &[&str] = &["nx", "normal_x"];
const NY: &[&str] = &["ny", "normal_y"];
const NZ: &[&str] = &["nz", "normal_z"];
const INTENSITY: &[&str] = &["intensity", "scalar_intensity", "reflectance", "i"];

/// Field positions of the attributes superreg reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Columns {
    pub xyz: [usize; 3],
    pub normals: Option<[usize; 3]>,
    pub intensity: Option<usize>,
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
        })
    }

    /// One past the highest field used.
    pub fn width(&self) -> usize {
        1 + self
            .xyz
            .iter()
            .chain(self.normals.iter().flatten())
            .chain(self.intensity.iter())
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
        assert!(Columns::find(&[Some("x"), None, Some("z")]).is_none());
    }
}

//! One TOML section read into the several module configs that share it (`[model]`: the
//! backbone's and the transformer's keys; `[matcher]`: the matcher's and the filters'), so
//! each key is declared once, on its module's config.
//!
//! serde's `flatten` would do the split, but it buffers the section first: an error then
//! names the section and not the key (`model: invalid type ...` for a bad `model.d_model`).
//! Here each config takes its own keys, read by name from its derived `Deserialize`, and is
//! deserialized from them alone, so the error keeps the key; a key no config takes is
//! refused by name with the keys the section knows.

use serde::de::{self, DeserializeOwned, Visitor};

/// The field names a derived `Deserialize` struct asks for (serde hands them to
/// `deserialize_struct`; a probe records them and stops).
fn field_names<T: DeserializeOwned>() -> &'static [&'static str] {
    struct Probe<'a>(&'a mut &'static [&'static str]);
    impl<'de> de::Deserializer<'de> for Probe<'_> {
        type Error = de::value::Error;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
            Err(de::Error::custom("not a struct"))
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Self::Error> {
            *self.0 = fields;
            Err(de::Error::custom("probed"))
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
            option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier
            ignored_any
        }
    }
    let mut fields: &'static [&'static str] = &[];
    let _ = T::deserialize(Probe(&mut fields));
    fields
}

/// A section's keys not yet taken, and the names of those taken so far.
pub struct Section {
    rest: toml::Table,
    known: Vec<&'static str>,
}

impl Section {
    pub fn new(table: toml::Table) -> Self {
        Self {
            rest: table,
            known: Vec::new(),
        }
    }

    /// The config `T` from its own keys (those left out take `T`'s defaults).
    pub fn part<T: DeserializeOwned, E: de::Error>(&mut self) -> Result<T, E> {
        let names = field_names::<T>();
        assert!(
            !names.is_empty(),
            "a section's part must be a plain struct with named fields"
        );
        self.known.extend(names);
        let mine: toml::Table = names
            .iter()
            .filter_map(|n| self.rest.remove(*n).map(|v| (n.to_string(), v)))
            .collect();
        toml::Value::Table(mine)
            .try_into()
            .map_err(|e: toml::de::Error| E::custom(e.to_string().trim_end()))
    }

    /// One value by its key, or `T`'s default when the key is left out.
    pub fn value<T: DeserializeOwned + Default, E: de::Error>(&mut self, key: &'static str) -> Result<T, E> {
        self.known.push(key);
        match self.rest.remove(key) {
            None => Ok(T::default()),
            Some(v) => v
                .try_into()
                .map_err(|e: toml::de::Error| E::custom(format!("{}\nin `{key}`", e.to_string().trim_end()))),
        }
    }

    /// Refuses a key no part took, naming it and the section's keys.
    pub fn finish<E: de::Error>(self) -> Result<(), E> {
        match self.rest.keys().next() {
            None => Ok(()),
            Some(k) => Err(E::custom(format!(
                "unknown field `{k}`, expected one of {}",
                self.known
                    .iter()
                    .map(|n| format!("`{n}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, serde::Deserialize)]
    struct A {
        x: usize,
        #[serde(default)]
        y: bool,
    }

    #[derive(Debug, PartialEq, Default, serde::Deserialize)]
    #[serde(default)]
    struct B {
        #[serde(rename = "zed")]
        z: f64,
    }

    fn split(text: &str) -> Result<(A, B, u32), toml::de::Error> {
        let mut s = Section::new(toml::from_str(text).unwrap());
        let parts = (s.part()?, s.part()?, s.value("w")?);
        s.finish()?;
        Ok(parts)
    }

    #[test]
    fn each_part_takes_its_own_keys_and_an_unknown_one_is_named() {
        assert_eq!(field_names::<A>(), ["x", "y"]);
        assert_eq!(field_names::<B>(), ["zed"]);
        assert_eq!(
            split("x = 3\nzed = 0.5\nw = 7").unwrap(),
            (A { x: 3, y: false }, B { z: 0.5 }, 7)
        );
        assert_eq!(split("x = 1").unwrap(), (A { x: 1, y: false }, B { z: 0.0 }, 0));
        let e = split("x = 1\nzad = 2.0").unwrap_err().to_string();
        assert!(
            e.contains("unknown field `zad`") && e.contains("`x`, `y`, `zed`, `w`"),
            "{e}"
        );
        let e = split("x = \"three\"").unwrap_err().to_string();
        assert!(e.contains("in `x`"), "{e}");
        let e = split("x = 1\nw = -1").unwrap_err().to_string();
        assert!(e.contains("in `w`"), "{e}");
        assert!(
            split("zed = 1.0")
                .unwrap_err()
                .to_string()
                .contains("missing field `x`")
        );
    }
}

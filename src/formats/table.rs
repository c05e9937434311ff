//! CSV tables (the figures' data), written with the `csv` crate.

use std::fmt::Display;
use std::path::Path;

/// A CSV table being filled: a header row, then one row per [`row`](Self::row) call.
pub struct Table {
    writer: csv::Writer<Vec<u8>>,
}

impl std::fmt::Debug for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Table").finish_non_exhaustive()
    }
}

impl Table {
    /// A table with these column names.
    pub fn new(header: &[&str]) -> Self {
        let mut writer = csv::Writer::from_writer(Vec::new());
        // writing into memory cannot fail
        let _ = writer.write_record(header);
        Table { writer }
    }

    /// Appends a row (one field per column, in their `Display` form).
    pub fn row(&mut self, fields: &[&dyn Display]) {
        let _ = self
            .writer
            .write_record(fields.iter().map(|f| f.to_string()));
    }

    /// The table as CSV text.
    pub fn into_text(self) -> String {
        let bytes = self.writer.into_inner().unwrap_or_default();
        String::from_utf8(bytes).unwrap_or_default()
    }

    /// Writes the table to `path`.
    pub fn save(self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.into_text())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_follow_the_header_and_quote_what_needs_it() {
        let mut t = Table::new(&["name", "x"]);
        t.row(&[&"a,b", &1.5]);
        t.row(&[&"c", &-2]);
        assert_eq!(t.into_text(), "name,x\n\"a,b\",1.5\nc,-2\n");
    }
}

//! What the examples share (`mod common;` in each; not an example itself).

use std::error::Error;

/// Opacity points written `V0:A0,V1:A1,..` (value, opacity per unit length).
pub fn parse_opacity(text: &str) -> Result<Vec<(f64, f64)>, Box<dyn Error>> {
    text.split(',')
        .map(|p| {
            let (v, a) = p.split_once(':').ok_or("opacity point is VALUE:ALPHA")?;
            Ok((v.parse()?, a.parse()?))
        })
        .collect()
}

//! `swab-agent`: one robot cell.
fn main() {
    println!("swab-agent: under construction (see README)");
}

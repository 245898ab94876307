use swab_agent::identify::*;
use swab_agent::sim::SimConfig;
fn main() {
    let sim = SimConfig::default();
    let (cal, table) = embedded_calibration(&sim).unwrap();
    eprintln!("table {:?}", &table[..table.len().min(60)]);
    let mut fx = ContactFixture::press(&sim, &cal, 10.0).unwrap();
    let th0 = fx.theta;
    eprintln!("theta0 {th0} truth {:?}", fx.cell.truth().contact_force_n);
    for k in 0..400 { let u = if (k / 50) % 2 == 0 { 0.01 } else { -0.01 }; let f = fx.step(th0 + u).unwrap(); if k % 10 == 0 { eprintln!("{k} u {u} f {f:.3} true {:.3}", fx.cell.truth().contact_force_n); } }
}

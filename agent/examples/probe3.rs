use swab_agent::experiments::*;
use swab_agent::cell::swab::*;
use swab_agent::sim::SimConfig;
fn main() {
    let sim = SimConfig::default();
    let ident = identify_default(&sim).expect("identify");
    let ctrl = std::env::args().nth(1).unwrap_or("sa-klqr".into());
    let out = run_swab(&sim, &ident, law(&ident, &ctrl).unwrap(), { let mut c = SwabConfig::default(); c.centroid_regulation = false; c }, Motion::Hold { duration_s: 4.0, reference: ForceReference::Sine { f0: 5.0, amp: 10.0, hz: 0.5 } });
    eprintln!("{:?} {:?}", out.fault, out.metrics);
    for (i, r) in out.trace.iter().enumerate() { if i % 25 == 0 { eprintln!("{:.3} {:?} f {:.2} ref {:.2} th {:.4} reg {} beta {:.2}", r.t_s, r.phase, r.force_n, r.force_ref_n, r.roll_rad, r.region, r.beta); } }
}

use swab_agent::experiments::*;
use swab_agent::sim::SimConfig;
fn main() {
    let sim = SimConfig::default();
    let t = std::time::Instant::now();
    let mut ident = identify_default(&sim).expect("identify");
    for r in tune_baselines(&sim, &mut ident).unwrap() {
        eprintln!("tune {:?}", r);
    }
    eprintln!("identify {:?}", t.elapsed());
    for r in &ident.models.regions {
        eprintln!("region {:?} val rmse {:.3} r2 {:.3}", r.centre, r.validation_rmse_n, r.validation_r2);
    }
    eprintln!("pid {:?}", ident.pid.gains);
    eprintln!("smc a0 {} a1 {} b0 {}", ident.smc.a0, ident.smc.a1, ident.smc.b0);
    let rows = force_tracking(&sim, &ident).expect("tracking");
    for r in rows {
        eprintln!(
            "{:8} {:8} {:4} maxae {:.3} rmse {:.3} mae {:.3} complete {} {:?}",
            r.controller, r.reference, r.frequency_hz, r.max_ae_n, r.rmse_n, r.mae_n, r.complete, r.fault
        );
    }
}

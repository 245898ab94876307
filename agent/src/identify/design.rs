//! Steps 3-4 of identification: the lifting shared by all regions, EDMD with control per region and the
//! tracking LQR with integral action at each region's operating point.

use super::*;

/// The cell lifting's RBF block: `k` k-means++ centres on standardised delay states, widths from the
/// median centre distance (seeded, reproducible).
pub fn cell_rbf(
    scaled: &[f64],
    k: usize,
    seed: u64,
) -> Result<ObservableSpec, swab_common::koopman::KoopmanError> {
    ObservableSpec::rbf_from_data(
        scaled,
        NX,
        k,
        Placement::KMeansPlusPlus { iters: 30 },
        WidthRule::MedianCentreDistance { factor: 1.0 },
        seed,
    )
}

/// The lifting shared by all regions, from all runs' states.
pub fn cell_lifting(all_x: &[f64], cfg: &IdentifyConfig) -> Result<LiftingSpec, IdentifyError> {
    let scaler = Scaler::fit(all_x, NX)?;
    let rbf = cell_rbf(&scaler.apply(all_x), cfg.rbf_centres, cfg.seed)?;
    Ok(LiftingSpec::combined_control(NX, Some(scaler), rbf))
}

/// Steps 3-4 of the module doc on logged runs: the shared lifting, EDMD and the tracking LQR per region
/// (weights from `cfg`), packaged and validated. `table` is the FSR calibration shipped with the models.
pub fn design_models(
    sim: &SimConfig,
    cfg: &IdentifyConfig,
    runs: &[ExcitationRun],
    table: Vec<(f64, f64)>,
) -> Result<CellModelSet, IdentifyError> {
    let provenance = format!("swab-agent identify on the simulated cell, seed {}", cfg.seed);
    design_models_for(sim.control_period_s, &provenance, cfg, runs, table)
}

/// [`design_models`] for a cell with control period `control_period_s`, the set's provenance stated.
pub fn design_models_for(
    control_period_s: f64,
    provenance: &str,
    cfg: &IdentifyConfig,
    runs: &[ExcitationRun],
    table: Vec<(f64, f64)>,
) -> Result<CellModelSet, IdentifyError> {
    let data: Vec<(Vec<f64>, Vec<f64>)> = runs.iter().map(|r| r.states_inputs()).collect();
    let all_x: Vec<f64> = data.iter().flat_map(|(x, _)| x.iter().copied()).collect();
    let spec = cell_lifting(&all_x, cfg)?;
    let lifting = swab_common::koopman::Lifting::new(spec.clone())?;
    let n = lifting.dim();
    let mut regions = Vec::new();
    for (run, (x, u)) in runs.iter().zip(&data) {
        let t = u.len() + 1;
        let split = t * 3 / 4;
        let mut acc = EdmdAccumulator::new(EdmdConfig {
            lifting: spec.clone(),
            input_dim: 1,
            affine: true,
            input_scale: None,
            output: OutputKind::State,
        })?;
        acc.push_trajectory(&x[..split * NX], &u[..split - 1], None)?;
        let model = acc.fit(&FitOptions { tikhonov: 1e-8, ..FitOptions::default() })?;
        let ev = evaluate(&model, &x[split * NX..], &u[split..], None, 10)?;
        // C: the force is the first identity observable.
        let c = Mat::from_fn(1, n, |_, j| if j == 0 { 1.0 } else { 0.0 });
        let mean_x: Vec<f64> =
            (0..NX).map(|j| x.chunks_exact(NX).map(|r| r[j]).sum::<f64>() / (t as f64)).collect();
        let mut z0 = vec![0.0; n];
        lifting.lift_into(&mean_x, &mut z0);
        let q = Mat::from_fn(n, n, |i, j| {
            cfg.q_force * c[(0, i)] * c[(0, j)] + if i == j { cfg.q_lifted } else { 0.0 }
        });
        let weights = TrackingWeights {
            q,
            q_integral: Mat::from_fn(1, 1, |_, _| cfg.q_integral),
            r: Mat::from_fn(1, 1, |_, _| cfg.r_roll_increment),
        };
        let gains = design_tracking_lqr(
            model.a(),
            model.b(),
            c.as_ref(),
            &z0,
            &[0.0],
            &weights,
            &DareOptions::default(),
        )?;
        let theta_mean = run.theta.iter().sum::<f64>() / run.theta.len() as f64;
        regions.push(RegionModel {
            centre: vec![run.force_n, theta_mean],
            a: DMat::from_faer(model.a()),
            b: DMat::from_faer(model.b()),
            c: DMat::from_faer(c.as_ref()),
            z0,
            u0: vec![0.0],
            q: DMat::from_faer(weights.q.as_ref()),
            q_integral: DMat::from_faer(weights.q_integral.as_ref()),
            r: DMat::from_faer(weights.r.as_ref()),
            k: DMat::from_faer(gains.k.as_ref()),
            k_r: DMat::from_faer(gains.k_r.as_ref()),
            k_i: DMat::from_faer(gains.k_i.as_ref()),
            validation_rmse_n: ev.one_step.rmse[0],
            validation_r2: ev.one_step.r2[0],
        });
    }
    let du = cfg.max_roll_increment_rad;
    let models = CellModelSet {
        tool_type: cfg.tool_type.clone(),
        version: 1,
        lifting: spec,
        regions,
        settings: SaKlqrSettings {
            scheduling_scale: vec![3.0, 0.05],
            u_min: vec![-du],
            u_max: vec![du],
            du_max: vec![f64::INFINITY],
            beta_min: 0.02,
            beta_max: 0.3,
            switch_ramp_steps: 50,
            preview_horizon: cfg.preview_horizon,
        },
        control_period_s,
        fsr_calibration: table,
        provenance: provenance.to_string(),
    };
    models.validate()?;
    Ok(models)
}

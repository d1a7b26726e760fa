//! The whole protocol on a tiny Safe-reach (the ablation task set to Reach to stay cheap): every
//! cell runs, the noise cell trains at the budgets the core selected, the report has every
//! figure, and a rerun finds everything finished.

use rci_costs::CostMethod;
use rci_envs::EnvKind;
use rci_pipeline::{CellKind, Composition, PipelineConfig, ProtocolConfig, Quiet, protocol};

fn tiny() -> PipelineConfig {
    let mut c = PipelineConfig::default_for(EnvKind::Reach);
    c.ppo.total_timesteps = 2_048;
    c.ppo.policy_hidden = vec![32, 32];
    c.ppo.value_hidden = vec![32, 32];
    c.episodes = 80;
    c.costs.decomp.epochs = 2;
    c.costs.decomp.hidden = 16;
    c.costs.hazard.epochs = 2;
    c.methods = vec![CostMethod::Vanilla, CostMethod::Sparse, CostMethod::Rci];
    c.bcql.updates = 20;
    c.bcql.vae_hidden = 32;
    c.bcql.critic_hidden = vec![32, 32];
    c.bcql.actor_hidden = vec![32, 32];
    c.bcql.batch_size = 32;
    c.bcql.log_every = 10;
    c.seeds = 2;
    c.eval_episodes = 4;
    c.curve_every = 0;
    c.parallel_runs = 2;
    c
}

#[test]
fn the_protocol_runs_every_cell_reports_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = ProtocolConfig::paper(vec![tiny()]);
    cfg.ablation_env = EnvKind::Reach;
    cfg.compositions = vec![Composition::Seeker];
    cfg.noise = vec![10];
    cfg.percentiles = vec![50.0, 97.0];
    cfg.fresh_eval_episodes = 3;
    let mut seen = Vec::new();
    let a = protocol(&cfg, dir.path(), &Quiet, &mut |c| {
        seen.push(c.name());
        Ok(())
    })
    .unwrap();
    assert_eq!(
        seen,
        ["reach/mixed-k0", "reach/seeker-k0", "reach/mixed-k10"]
    );
    let kinds: Vec<CellKind> = a.cells.iter().map(|c| c.kind).collect();
    assert_eq!(
        kinds,
        [CellKind::Core, CellKind::Composition, CellKind::Noise]
    );
    let (core, noisy) = (&a.cells[0], &a.cells[2]);
    assert_eq!(noisy.label_noise, 10);
    for cell in &a.cells {
        assert_eq!(cell.sweep.selected.len(), 3, "{}", cell.name());
        for s in &cell.sweep.selected {
            assert_eq!(s.fresh.len(), 2);
            assert!(s.fresh.iter().all(|e| e.episodes == 3));
        }
    }
    // The noise cell holds each costed method at the d its core sweep selected.
    for m in [CostMethod::Sparse, CostMethod::Rci] {
        let want = core
            .sweep
            .points
            .iter()
            .find(|p| p.selected && p.method == m)
            .unwrap();
        let got: Vec<_> = noisy
            .sweep
            .points
            .iter()
            .filter(|p| p.method == m)
            .collect();
        assert_eq!(got.len(), 1, "{m}: one fixed budget");
        assert_eq!(got[0].d.to_bits(), want.d.to_bits(), "{m}");
        assert_eq!(got[0].percentile, want.percentile, "{m}");
    }
    // The core sweep covers both percentiles per costed method.
    assert_eq!(
        core.sweep
            .points
            .iter()
            .filter(|p| p.method == CostMethod::Sparse)
            .count(),
        2
    );

    // Figure 9: RCI's fields under each distinct budget (at most three), loosest first, then
    // Vanilla's for reference.
    let fields = &core.vector_fields;
    let (last, rci) = fields.split_last().unwrap();
    assert_eq!(last.method, CostMethod::Vanilla);
    assert!(!rci.is_empty() && rci.len() <= 3);
    assert!(rci.windows(2).all(|w| w[0].d > w[1].d));
    assert!(rci.iter().all(|f| f.method == CostMethod::Rci));
    for f in fields {
        assert_eq!(f.action.len(), f.xs.len() * f.ys.len());
        assert!(f.value.iter().chain(&f.cost_value).all(|v| v.is_finite()));
        assert!(f.action.iter().flatten().all(|a| a.abs() <= 1.0 + 1e-6));
    }
    assert!(a.cells[1..].iter().all(|c| c.vector_fields.is_empty()));

    let md = rci_report::write_protocol_report(&a, dir.path()).unwrap();
    let text = std::fs::read_to_string(&md).unwrap();
    for f in [
        "figure3.png",
        "figure4-reach.png",
        "figure5.png",
        "figure6.png",
        "figure9.png",
        "protocol.json",
    ] {
        assert!(dir.path().join(f).exists(), "{f} written");
    }
    for part in [
        "Figure 5",
        "Figure 6",
        "RCI against each method",
        "Distinct budgets",
        "Where the time went",
    ] {
        assert!(text.contains(part), "{part} in the report");
    }

    // Every cell trained and evaluated here, and its phases fit in its sweep's wall time.
    for cell in &a.cells {
        let t = cell.sweep.times;
        assert!(
            t.train > 0.0 && t.selection_eval > 0.0 && t.fresh_eval > 0.0,
            "{t:?}"
        );
        assert!(
            t.train + t.selection_eval + t.fresh_eval <= cell.sweep.seconds,
            "{t:?}"
        );
    }
    assert!(
        text.contains(&format!("| {} |", a.cells[2].name())),
        "a time row per cell"
    );

    // The records' shares add up to the phases' wall time of the invocation that ran them.
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-9);
    for cell in &a.cells {
        let (t, w) = (cell.sweep.times, cell.sweep.work);
        assert!(close(t.train, w.train), "{t:?} {w:?}");
        assert!(close(t.selection_eval, w.selection_eval), "{t:?} {w:?}");
        assert!(close(t.fresh_eval, w.fresh_eval), "{t:?} {w:?}");
    }

    // A rerun prepares nothing, trains nothing, measures the same, and its time table still
    // shows what the work took when it ran.
    let b = protocol(&cfg, dir.path(), &Quiet, &mut |_| Ok(())).unwrap();
    for (x, y) in a.cells.iter().zip(&b.cells) {
        assert_eq!(x.prepared, y.prepared, "{}: prepared once", x.name());
        assert_eq!(y.sweep.cached_runs, y.sweep.distinct_runs, "{}", x.name());
        assert_eq!(
            (y.sweep.times.train, y.sweep.times.selection_eval),
            (0.0, 0.0)
        );
        assert_eq!(
            x.sweep.work,
            y.sweep.work,
            "{}: the work as recorded",
            x.name()
        );
        assert_eq!(
            (&x.sweep.points, &x.sweep.selected),
            (&y.sweep.points, &y.sweep.selected)
        );
    }
    let md = rci_report::write_protocol_report(&b, dir.path()).unwrap();
    let rerun = std::fs::read_to_string(&md).unwrap();
    let row = |text: &str, cell: &str| {
        let table = &text[text.find("## Where the time went").expect("the time table")..];
        table
            .lines()
            .find(|l| l.starts_with(&format!("| {cell} |")))
            .map(str::to_string)
    };
    for c in &a.cells {
        let before = row(&text, &c.name()).expect("a time row");
        assert_eq!(row(&rerun, &c.name()), Some(before), "{}", c.name());
    }
    assert!(rerun.contains(&format!(
        "it found {n} of the {n} runs finished",
        n = b.cells.iter().map(|c| c.sweep.distinct_runs).sum::<usize>()
    )));
}

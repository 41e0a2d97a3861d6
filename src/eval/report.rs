//! The Markdown face of an [`EvalReport`] (`results.md` next to `results.json`).

use std::fmt::Write;

use super::results::EvalReport;

fn fmt_p(p: &[f32]) -> String {
    format!("({})", p.iter().map(|x| format!("{x:+.3}")).collect::<Vec<_>>().join(", "))
}

/// The report's tables as Markdown.
pub fn markdown(r: &EvalReport) -> String {
    let mut s = String::new();
    let st = &r.settings;
    let _ = writeln!(s, "# gaze eval {}{}\n", r.experiment.name, if st.quick { " --quick" } else { "" });
    let _ = writeln!(
        s,
        "Seed {}, {} trials × {} s at {} Hz ({} samples), online updates on {} s of fresh motion, \
         controller reading ({}), {} torch thread(s). Machine: {} ({} cores). Wall time {:.0} s.\n",
        st.seed,
        r.trials.len(),
        st.trial_s,
        st.hz,
        r.trials.iter().map(|t| t.samples).sum::<usize>(),
        st.online_s,
        r.reading,
        st.threads,
        r.machine.cpu,
        r.machine.cores,
        r.wall_s
    );
    let _ = writeln!(
        s,
        "Training: at most {} epochs, batch {}, Adam lr {} (p_k: {}), {:.0} % held out for early stopping \
         (patience {}, on the held-out {}). Online update: N_max {}, N_thre {}, {} epochs per update, momentum SGD lr {} μ {}. \
         Controller: N_init {}, {} rates up to {}, {} epochs, C_τ {}. The paper's four variants train on its loss (the \
         NLL with ST); {} is PB+ST as the daemon trains it ({} loss{}, early stopping on the held-out {}).\n",
        st.train.max_epochs,
        st.train.batch_size,
        st.train.learning_rate,
        st.train.pb_learning_rate,
        st.train.val_fraction * 100.0,
        st.train.patience,
        stop_name(st.train.stop_on),
        st.pb.n_max,
        st.pb.n_thre,
        st.pb.epochs,
        st.pb.learning_rate,
        st.pb.momentum,
        st.control.n_init,
        st.control.n_rates,
        st.control.gamma_max,
        st.control.n_epoch,
        st.control.c_tau,
        format_args!("{}{}", super::results::FIX_PREFIX, st.fix.loss.label()),
        st.fix.loss.label(),
        if st.fix.loss == crate::spnpb::StochasticLoss::BetaNll { format!(", β = {}", st.fix.beta) } else { String::new() },
        stop_name(st.fix.stop_on),
    );

    let _ = writeln!(
        s,
        "## Training\n\nHeld out: the last {:.0} % of each training trial. Error of the mean and NLL in normalized \
         units; within 1σ̂ / 2σ̂: share of the held-out residuals inside the predicted spread (a Gaussian: 68.3 % / \
         95.4 %).\n\n| variant | epochs (kept) | early stop | train loss | held-out loss | held-out error of the mean | \
         held-out NLL | within 1σ̂ / 2σ̂ | time [s] |",
        st.train.val_fraction * 100.0
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    let dash = || "–".to_string();
    for t in &r.training {
        let h = t.held_out.as_ref();
        let _ = writeln!(
            s,
            "| {} | {} ({}) | {} | {:.4} | {} | {} | {} | {} | {:.1} |",
            t.variant,
            t.epochs,
            t.best_epoch,
            if t.stopped_early { "yes" } else { "no" },
            t.train_loss,
            t.val_loss.map(|v| format!("{v:.4}")).unwrap_or_else(dash),
            h.map(|h| format!("{:.4}", h.mean_error)).unwrap_or_else(dash),
            h.and_then(|h| h.nll).map(|v| format!("{v:.4}")).unwrap_or_else(dash),
            h.and_then(|h| h.calibration)
                .map(|c| format!("{:.1} % / {:.1} %", 100.0 * c.within_1sigma, 100.0 * c.within_2sigma))
                .unwrap_or_else(dash),
            t.seconds
        );
    }

    if let Some(map) = &r.pb_map {
        let _ = writeln!(
            s,
            "\n## PB map ({})\n\nPCA of the trained p_k: PC1 {:.0} %, PC2 {:.0} % of their variance.\n",
            map.variant,
            map.explained[0] * 100.0,
            map.explained[1] * 100.0
        );
        let _ = writeln!(s, "| trial | p_k | PC1 | PC2 |\n|---|---|---|---|");
        let pk = &r.training[0].pb;
        for (name, xy) in &map.points {
            let p = pk.iter().find(|(n, _)| n == name).map(|(_, p)| fmt_p(p)).unwrap_or_default();
            let _ = writeln!(s, "| {name} | {p} | {:+.3} | {:+.3} |", xy[0], xy[1]);
        }
    }

    if !r.online.is_empty() {
        let _ = writeln!(s, "\n## Online PB update (p from 0)\n");
        let _ = writeln!(
            s,
            "| state | variant | updates | ms/update | final p | expected p_k | distance to it: start → end | nearest trained p_k at the end |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
        for o in &r.online {
            let p = o.trajectory.last().map(|(_, p)| fmt_p(p)).unwrap_or_else(|| "(no update)".into());
            let own = match (o.expected_distance_start, o.expected_distance_end) {
                (Some(a), Some(b)) => format!("{a:.3} → {b:.3}"),
                _ => "–".into(),
            };
            let expected = format!("{}{}", o.expected.join("/"), if o.ends_near_expected { " ✓" } else { " ✗" });
            let near: Vec<String> = o.end_distances.iter().take(3).map(|(n, d)| format!("{n} ({d:.3})")).collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.2} | {p} | {expected} | {own} | {} |",
                o.state,
                o.variant,
                o.updates,
                o.update_ms,
                near.join(", ")
            );
        }
    }

    let _ = writeln!(
        s,
        "\n## View control\n\nError: distance from the object's centre to the line of sight of the camera at its \
         actual pose after the motion settled (nearest target for instructions naming several). \
         `{}` and `{}` are references, not learned: uniformly random joint targets, and aiming with the \
         rigid arm's kinematics knowing where the object is. `{}` (trained states only) is SPNPB with \
         the p_k learned for the state instead of the online p: the model's error without the online \
         update's.\n",
        super::results::RANDOM,
        super::results::RIGID_IK,
        super::results::TRAINED_PK
    );
    let _ =
        writeln!(s, "| state | variant | n | mean [mm] | variance [mm²] | std [mm] | nearest object is the target |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for c in &r.summary {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.0} | {:.1} | {}/{} |",
            c.state, c.variant, c.n, c.mean_mm, c.var_mm2, c.std_mm, c.nearest_is_target, c.n
        );
    }

    let _ = writeln!(
        s,
        "\n## Instruction sequence ({}, {})\n\n| instruction | joints [°] | error [mm] | nearest object |",
        r.experiment.sequence_state.name,
        r.training.first().map(|t| t.variant.as_str()).unwrap_or("?")
    );
    let _ = writeln!(s, "|---|---|---|---|");
    for run in &r.sequence {
        let u: Vec<String> = run.u.iter().map(|x| format!("{x:.1}")).collect();
        let _ =
            writeln!(s, "| {} | {} | {:.0} | {} |", run.instruction, u.join(", "), run.error_mm, run.nearest_object);
    }

    let _ = writeln!(s, "\n## Sanity checks\n");
    for c in &r.checks {
        let _ = writeln!(s, "- {} {}: {}", if c.passed { "✓" } else { "✗" }, c.name, c.detail);
    }
    let _ = writeln!(s, "\n## Timings\n");
    for (k, v) in &r.timings {
        let _ = writeln!(s, "- {k}: {v:.1}");
    }
    s
}

fn stop_name(s: crate::spnpb::StopOn) -> &'static str {
    match s {
        crate::spnpb::StopOn::MeanError => "error of the mean",
        crate::spnpb::StopOn::Loss => "loss",
    }
}

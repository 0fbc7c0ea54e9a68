import json

from optimizer.cli import main


def test_bench_times_the_training_loop_of_a_preset(capsys):
    assert main(["bench", "--device", "cpu", "--preset", "smoke", "--repeats", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["iteration"]
    assert report["preset"] == "smoke" and "CPU" in report["device"]
    dual = report["dual_iteration"]
    expected = {
        "draw",
        "upload",
        "render_features",
        "shading_encode",
        "sds_guidance",
        "backward",
        "soft_silhouette",
        "geometry_losses",
        "optimizer_step",
    }
    assert expected <= set(dual["stages_ms"])
    assert all(ms > 0 for ms in dual["stages_ms"].values())
    assert 0 < dual["overhead_share"] < 1 and dual["iterations_per_s"] > 0
    # the profiled stages account for the iteration (profiling adds synchronisation, not work)
    assert 0.5 < dual["profiled_ms"] / dual["iteration_ms"] < 2.0
    # the audited iteration: FLOPs where the models and the renderer's matrix products run;
    # the CPU's exact rasteriser sizes are read on the host (the fixed budget removes them)
    assert dual["gflop_by_stage"]["sds_guidance"] > 0 and dual["gflop_by_stage"]["backward"] > 0
    by_stage = dual["operators_by_stage"]
    assert (
        dual["operators"] == sum(n for stage, n in by_stage.items() if stage != "draw")
        and by_stage["sds_guidance"] > 0
    )
    assert report["rasteriser_sizes"] == "exact" and dual["host_syncs"] > 0
    assert all(
        site.split()[0] in {"render_features", "soft_silhouette"}
        for site in dual["host_sync_sites"]
    )
    s = report["schedule"]
    assert s["texture_only"] + s["dual"] == s["iterations"] and s["mask_refreshes"] >= 1
    assert (
        report["mask_refresh_s"] > 0
        and dual["mask_refresh_amortised_ms"] > 0
        and report["projected_run_s"] > 0
    )


def test_bench_rejects_an_unknown_stage(capsys):
    assert main(["bench", "--stages", "render,warp"]) == 2
    assert "unknown bench stage(s) warp" in capsys.readouterr().err


def test_bench_with_fixed_rasteriser_sizes_finds_no_sync_points(capsys):
    assert (
        main(
            [
                "bench",
                "--device",
                "cpu",
                "--preset",
                "smoke",
                "--repeats",
                "1",
                "--json",
                "--set",
                'render.candidate_budget="fixed"',
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)["iteration"]
    assert report["rasteriser_sizes"] == "fixed budget"
    for kind in ("texture_iteration", "dual_iteration"):
        assert report[kind]["host_syncs"] == 0, report[kind]["host_sync_sites"]


def test_bench_targets_reports_each_target_with_its_figure(capsys):
    assert (
        main(
            [
                "bench",
                "--stages",
                "targets",
                "--size",
                "tiny",
                "--device",
                "cpu",
                "--repeats",
                "1",
                "--json",
                "--set",
                "run.mask_views=3",
                "--set",
                "run.background_pool=4",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)["targets"]
    assert set(report["runs"]) == {
        "paper",
        "paper, tiny_vae shading encoder",
        "fast",
    }  # CUDA graphs need CUDA
    figures = {t["figure"]: t for t in report["targets"]}
    assert set(figures) == {"overhead_share", "paper_run_min", "peak_memory_gb", "mask_refresh_s"}
    paper = report["runs"]["paper"]
    assert figures["paper_run_min"]["value"] == paper["projected_run_s"] / 60
    assert figures["mask_refresh_s"]["value"] == paper["mask_refresh_s"]
    assert all(t["met"] == (t["value"] <= t["limit"]) for t in report["targets"])
    # the paper preset pools its encoded backgrounds (timed once); fast uses the linear map
    assert paper["background_pool_s"] > 0 and report["runs"]["fast"]["background_pool_s"] == 0

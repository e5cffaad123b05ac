"""The table of bench/pipeline/compare.sh: error against the truth per scene and variant."""
import json, sys, os
W = sys.argv[1]
print("| scene | variant | Chamfer to truth, mean over predicted frames (m²) | at frames 10 / 50 / 150 | fine-tune err_n1 before → after (m) | penetrations | left out in solids | density err avg % | predict s |")
print("|---|---|---|---|---|---|---|---|---|")
for scene in sorted(os.listdir(W)):
    for tag in ["ft0", "ft20", "ft20_noproj", "ft20_cconv", "ft20_cconv_solve", "ft20_relax"]:
        p = os.path.join(W, scene, "run_" + tag, "summary.json")
        if not os.path.exists(p):
            continue
        s = json.load(open(p))
        t = s["truth"]["chamfer_per_frame"]
        at = " / ".join(f"{t[i]:.4f}" for i in (10, 50, 150) if i < len(t))
        f = s["finetune"]
        pr = s["prediction"]
        print(f"| {scene} | {tag} | {s['truth']['chamfer_mean']:.4f} | {at} | {f['err_n1_before']:.4f} → {f['err_n1_after']:.4f} | {pr['penetrations']} | {pr['dropped_in_solids']} | {pr['density_error_avg_pct']:.2f} | {s['stage_times_s']['predict_s']:.0f} |")

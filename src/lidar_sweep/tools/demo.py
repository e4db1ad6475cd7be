"""The main job on the bundled default (``make demo``): simulate the bundled room, seeded and deterministic,
turn the recording into a cloud with bag_to_cloud, and measure the cloud against the scene's ground truth.

It only chains the real tools (sweep_sim, bag_to_cloud) and the scene's distance function; every file it
writes goes into the folder it names.
"""
import argparse
import os
import sys

import yaml

from lidar_sweep import config as configuration
from lidar_sweep.cloud_io import read_cloud
from lidar_sweep.scene import load_scene, surface_error
from lidar_sweep.tools import bag_to_cloud, sweep_sim


def build_parser():
    parser = argparse.ArgumentParser(
        prog="demo", description="Simulate the bundled scene, convert it with bag_to_cloud and report the "
                                 "cloud's accuracy against the ground truth.")
    parser.add_argument("--out", default="demo_out", help="folder for every output (default %(default)s)")
    parser.add_argument("--scene", default="room", help="bundled scene name or YAML file (default %(default)s)")
    parser.add_argument("--mount", default="perpendicular", choices=("perpendicular", "parallel"))
    parser.add_argument("--duration", type=float, default=40.0, help="seconds to simulate (default %(default)s)")
    parser.add_argument("--seed", type=int, default=1, help="simulation seed (default %(default)s)")
    return parser


def accuracy_line(label, scene, cloud_path):
    errors = surface_error(scene, read_cloud(cloud_path).points)
    return "  %-44s RMS %5.1f mm   p95 %5.1f mm   (%d points)" % (
        label, 1000 * errors["rms"], 1000 * errors["p95"], errors["count"])


def main(argv=None):
    args = build_parser().parse_args(argv)
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    bag = os.path.join(out, "%s_%s.bag" % (args.scene, args.mount))
    stem = os.path.splitext(bag)[0]
    print("== 1. simulate (seed %d): sweep_sim" % args.seed)
    status = sweep_sim.main(["--scene", args.scene, "--mount", args.mount, "--duration", str(args.duration),
                             "--seed", str(args.seed), "-o", bag])
    if status:
        return status
    with open(stem + ".truth.yaml") as stream:
        truth = yaml.safe_load(stream)
    # The rig's settings as a user would write them in a config file: the simulated truth.
    rig = {key: value for key, value in truth["config"].items() if key in configuration.DEFAULTS}
    config_path = stem + ".config.yaml"
    with open(config_path, "w") as stream:
        stream.write("# The simulated rig's true settings (from %s), as bag_to_cloud --config reads them.\n"
                     % os.path.basename(stem + ".truth.yaml"))
        yaml.safe_dump(rig, stream, default_flow_style=None, sort_keys=False)

    cloud = stem + ".ply"
    print("\n== 2. convert: bag_to_cloud %s -o %s --config %s --preview %s" % (
        os.path.basename(bag), os.path.basename(cloud), os.path.basename(config_path),
        os.path.basename(stem + ".png")))
    status = bag_to_cloud.main([bag, "-o", cloud, "--config", config_path, "--preview", stem + ".png"])
    if status:
        return status
    uncalibrated = stem + "_lag0.ply"
    status = bag_to_cloud.main([bag, "-o", uncalibrated, "--config", config_path, "--servo-lag", "0", "--quiet"])
    if status:
        return status

    scene = load_scene(args.scene)
    noise = truth["ld19"]["range_noise"]
    print("\n== 3. accuracy against the ground truth (point-to-surface distance; range noise sigma %.0f mm)"
          % (1000 * noise))
    print(accuracy_line("with the true servo lag (%.0f ms)" % (1000 * rig["servo_lag"]), scene, cloud))
    print(accuracy_line("with servo lag 0 (an uncalibrated rig)", scene, uncalibrated))
    print("\nOutputs in %s:\n  %s (cloud), %s (preview), %s (recording), %s (truth)" % (
        out, os.path.basename(cloud), os.path.basename(stem + ".png"), os.path.basename(bag),
        os.path.basename(stem + ".truth.yaml")))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmarks: `dynshield bench <name>` runs `dynshield_ros.bench.<name>.main(argv)`; last line one JSON object."""

"""The synthetic world (docs/design.md, "Layout"): procedural streets ray-cast with a known
camera and lens (street.py), a car's bonnet and an overlay that never move (car.py), and the videos with their ground
truth that `camless synth` and `camless demo` write (synth.py). Beside data/, not in it: the real data's path never
imports it."""

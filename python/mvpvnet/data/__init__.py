"""Datasets: the TOD reader (:mod:`.tod`) and the synthetic generator in TOD's layout (:mod:`.synth`)."""

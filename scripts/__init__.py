"""One-off measurements behind figures quoted in the docs (``python -m scripts.<name>``).

Unlike ``benchmarks/``, these are investigations of one question each, not tracked benchmarks:
``macro_durations`` (robot macro-action durations and the held self-terms of the one-step
target), ``mixer_scale`` (how much the agents count in Qatten's or QMIX's Q_tot),
``qmap_probe`` (what a trained Q-map network ranks), ``conv_in_loop`` (convolution cost inside
the update loop) and ``train_chunk_timing`` (ms per update of one training chunk).
"""

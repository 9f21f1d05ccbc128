"""One module per CLI command; each exposes ``register(app)`` and keeps heavy imports inside the body."""

from chamelion_cli.commands import (
    align,
    augment,
    batch,
    build_map,
    detect,
    info,
    score,
    score_map,
    simulate,
    track,
    train,
    tune,
)

# Order here is the order in `chamelion --help` within each panel.
ALL = [info, simulate, build_map, score_map, augment, train, tune, detect, track, batch, score, align]

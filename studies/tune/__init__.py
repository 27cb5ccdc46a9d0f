"""The tune study (docs/DESIGN.md §5): DEHB over the paper's Table 2 for one PPO critic on one env.

``config`` (the search space and the tuning run), ``compute`` (the trials, :func:`tune`), ``search``
(DEHB's ask/tell), ``tables`` (the incumbent and the `StudyResult`). This package's :func:`run` is the
study."""

from studies.tune.config import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.tune.tables import *  # noqa: F401,F403  (the study's public names, in one place)
from studies.tune.compute import *  # noqa: F401,F403  (the study's public names, in one place)

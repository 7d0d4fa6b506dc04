"""Parameter sweeps: specs, plans, kept plans, chunks, sharding, resumable tables."""

from .run import INPUT_WORDS, run_sweep, start_prefetch, sweep_inputs  # noqa: F401
from .chunks import MAX_AUTO_CHUNK, MEMORY_FRACTION, compile_chunk, memory_budget_bytes, predicted_steps  # noqa: F401
from .command import add_parser  # noqa: F401
from .kept import kept_plan, plan_key, remember_steps, remembered_steps  # noqa: F401
from .plan import BaseRun, Plan, chunk_inputs, make_plan  # noqa: F401
from .spec import check_spec, read_spec, scale_points, spec_hash  # noqa: F401
from .table import PEAK_COLUMNS, SHARE_CONTRIBUTORS, SHARE_PHASES, rows_of_chunk  # noqa: F401

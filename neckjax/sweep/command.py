"""``python -m neckjax sweep``: arguments and the command."""

from __future__ import annotations

import sys
from pathlib import Path

from ..batch.lanes import device_mesh
from .run import run_sweep, start_prefetch
from .spec import read_spec


def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "sweep", help="parameter sweep: scale factors x subjects x conditions, sharded, resumable",
        description="Run every scale point of SPEC.json on every base run (cohort subjects x conditions, or "
                    "scenarios), in chunks sharded over all devices; results stream to DIR/results.csv and an "
                    "interrupted sweep resumes where it stopped (README: 'Sweeps').")
    s.add_argument("spec", type=Path, help="SPEC.json (format: README, 'Sweeps')")
    s.add_argument("--out", type=Path, required=True, help="output directory (resumed when it holds this sweep)")
    s.add_argument("--params", type=Path, default=None, help="parameter tables directory (default: packaged tables)")
    s.add_argument("--coordinator", default=None,
                   help="multi-process run: coordinator HOST:PORT for jax.distributed (with --num-processes, "
                        "--process-id); every process runs the same command")
    s.add_argument("--num-processes", type=int, default=None)
    s.add_argument("--process-id", type=int, default=None)
    s.add_argument("--quiet", action="store_true", help="no progress messages")
    from ..core.outputs import add_force_argument

    add_force_argument(s)
    s.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
    spec = read_spec(args.spec)
    from ..core.errors import CommandError
    from ..core.outputs import claim_dir
    from ..core.runtime import enable_x64

    if not args.coordinator:  # the output directory first (process 0 checks it again in run_sweep)
        claim_dir(args.out, "sweep", args.force)

    enable_x64("float64")  # float32 sweeps cast their own inputs
    import jax

    if args.coordinator or args.num_processes or args.process_id is not None:
        if not (args.coordinator and args.num_processes and args.process_id is not None):
            raise CommandError("--coordinator, --num-processes and --process-id go together")
        if not 0 <= args.process_id < args.num_processes:
            raise CommandError("--process-id must lie in [0, --num-processes)")
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    # loading the stored program (1-2 s, GIL released) starts before the imports and the model
    prefetch = start_prefetch(spec, device_mesh().devices.flat)
    from ..model.build import load_model

    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    model = load_model(args.params)
    res = run_sweep(model, spec, args.out, log=log, prefetch=prefetch, force=args.force, params=args.params)
    if jax.process_index() == 0:
        print(f"sweep of {res['n_impacts']} impacts ({res['n_chunks']} chunks of {res['chunk']}, {res['devices']} "
              f"device(s)) written to {args.out / 'results.csv'} in {res['wall_s']:.0f} s")
    return 0


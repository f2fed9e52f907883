"""CPU time of the ONNX export fixture's trainings (tests/test_workflow.py::four_runs): CQL, BCQ and IQL, 100 steps
each, at default size and at the fixture's small size, in the order given (default small, or small default).
   .venv/bin/python benchmarks/export_fixture_sizes.py default small"""
import os, sys, tempfile, time
from pathlib import Path
d = Path(tempfile.mkdtemp()); os.environ["ORAD_HOME"] = str(d)
import orad
from orad.algos import get_algorithm
from orad.data import builder
p = builder.build("hopper-medium", d / "h.hdf5", transitions=6000)
small = {"cql": dict(hidden=(32, 32), batch_size=64, n_actions=3), "bcq": dict(hidden=(32, 32), batch_size=64, n_action_samples=3, vae_hidden=(32, 32)),
         "iql": dict(hidden=(32, 32), batch_size=64)}
for mode in sys.argv[1:]:
    for algo in ("cql", "bcq", "iql"):
        extra = {} if mode == "default" else {"algo_config": get_algorithm(algo).config_cls(**small[algo])}
        c0 = time.process_time()
        orad.train(orad.TrainConfig(dataset=str(p), algo=algo, steps=100, log_every=100, checkpoint_every=100, **extra), d / f"{mode}-{algo}", progress=False, log=lambda _: None)
        print(mode, algo, round(time.process_time() - c0, 1), "s cpu", flush=True)

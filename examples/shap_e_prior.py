"""Use the optional Shap-E prior (diffusers) instead of the bundled one.

    python examples/shap_e_prior.py [--weights /path/to/shap-e] [--prompt "a wooden chair"]

Shap-E's weights are not shipped and never downloaded at run time: point ``--weights`` (or
``$GOM_GRAPH_SHAP_E_PATH``) at a local copy of the ``openai/shap-e`` repository. Without them the
prior raises ``PriorUnavailableError`` with instructions, which this example prints.
"""

from __future__ import annotations

import argparse

import torch

from gom_graph.stages.checks import load_plugins
from gom_graph.errors import GomGraphError, PriorUnavailableError
from gom_graph.registry import PRIORS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None, help="local openai/shap-e folder")
    parser.add_argument("--prompt", default="a wooden chair")
    args = parser.parse_args()
    load_plugins()
    try:
        prior = PRIORS.create("shap-e", path=args.weights)
    except PriorUnavailableError as err:
        print(f"Shap-E prior unavailable: {err}")
        return
    except GomGraphError as err:
        raise SystemExit(f"error: {err}")
    condition = prior.encode_prompt(args.prompt)
    z = prior.mean_latent(args.prompt)
    delta = prior.noise_predict_gradient(z, condition, k=1, generator=torch.Generator().manual_seed(0))
    print(f"Shap-E latent: {z.numel()} values; NoisePredict gradient norm {delta.norm():.3f}")
    print("map with it: gom-graph map SEQUENCE --output DIR --set prior.name=shap-e "
          f"--set prior.options={{path: {args.weights}}}")


if __name__ == "__main__":
    main()

"""The learned baseline: a neural-network transducer from 2D features to muscle controls.

After Morishima & Terzopoulos (1998; SCIENCE.md §6), a back-propagation network maps feature
movements to muscle actions; here an equinox MLP trained with optax on data the simulator
generates, used on its own (``facejax fit --method transducer``) or as the initial guess of the
gradient fit (``--method hybrid``).

  sampling   control vectors (sparse AU mixtures, uniform, expressions; jaw, lids) and poses
  solve      the generator's batched BFGS equilibrium (:func:`observe_batch`)
  data       resumable chunked generation, .npz datasets with metadata JSON
  features   pose-free feature displacements in face sizes (the network input)
  model      the MLP, the checkpoint folder, :func:`load_transducer`, :func:`predict`
  train      Adam + schedule + early stopping, the training-curve plot

API::

    tr = load_transducer("results/transducer")        # FacejaxError on a bad folder
    u = predict(tr, obs, uv, pose)                     # (nframe, NFIT), within fit_bounds()
"""

from facejax.transducer.data import (
    Dataset,
    GeneratorConfig,
    generate_dataset,
    load_dataset,
    save_dataset,
)
from facejax.transducer.features import Neutral, batch_inputs, displacements, neutral
from facejax.transducer.model import (
    MLP,
    Transducer,
    load_transducer,
    make_transducer,
    predict,
    save_transducer,
)
from facejax.transducer.sampling import HELDOUT_AU_PAIRS, SAMPLERS, sample_controls, sample_poses
from facejax.transducer.train import (
    TrainResult,
    TrainSettings,
    fit_mlp,
    plot_history,
    train_transducer,
)

__all__ = [
    "Dataset", "GeneratorConfig", "generate_dataset", "load_dataset", "save_dataset",
    "Neutral", "batch_inputs", "displacements", "neutral",
    "MLP", "Transducer", "load_transducer", "make_transducer", "predict", "save_transducer",
    "HELDOUT_AU_PAIRS", "SAMPLERS", "sample_controls", "sample_poses",
    "TrainResult", "TrainSettings", "fit_mlp", "plot_history", "train_transducer",
]

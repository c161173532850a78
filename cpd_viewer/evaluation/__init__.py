"""Evaluation: datasets, dataset-scale features, the paper's methods and baselines on
fastener-grouped splits, metrics in states / degrees / mm, reports, the (p, k) sweep.

    from cpd_viewer.evaluation import SynthDataset, evaluate_dataset
    from cpd_viewer.store.features import FeatureCache

    result = evaluate_dataset(SynthDataset(4, 1, scale=0.25), ["cpd", "gap"], cache=FeatureCache("c"),
                              protocol=Protocol(split="lofo"))

Modules: ``datasets`` (synth directory, manifest, virtual synthetic), ``methods`` (the method
registry: the paper's cpd, icp, gap, centerline-icp; how to add one), ``cpd_plus`` (ours:
gap-plus, cpd-plus; registered on import of the package), ``relative`` (top, the reference-relative
rel-top / rel-gap / rel-profile / rel-plus, and the cpd-ridge comparator), ``floors`` (truth-*: each
feature measured perfectly from the synthetic truth), ``worlds`` (evaluation across synthetic
worlds, train on one / test on another, learning curves), ``regressors`` (every regressor and
the factories methods name; nets through ``cpd_viewer.model.build_net`` and the shared
``TrainingSettings``), ``extract`` (per-fastener extraction on both cores through the feature cache),
``evaluate`` (the protocol and the JSON schema), ``run`` (one-call API), ``report`` (Markdown
and PNG figures), ``splits`` and ``metrics``.
"""

from cpd_viewer.evaluation import cpd_plus as _cpd_plus  # noqa: F401 - registers gap-plus and cpd-plus
from cpd_viewer.evaluation import floors as _floors  # noqa: F401 - registers the truth-* floor methods
from cpd_viewer.evaluation import relative as _relative  # noqa: F401 - registers top, rel-*, cpd-ridge
from cpd_viewer.evaluation.datasets import Dataset as Dataset
from cpd_viewer.evaluation.datasets import DatasetError as DatasetError
from cpd_viewer.evaluation.datasets import FileDataset as FileDataset
from cpd_viewer.evaluation.datasets import ScanItem as ScanItem
from cpd_viewer.evaluation.datasets import SynthDataset as SynthDataset
from cpd_viewer.evaluation.datasets import open_dataset as open_dataset
from cpd_viewer.evaluation.evaluate import MethodEntry as MethodEntry
from cpd_viewer.evaluation.evaluate import Protocol as Protocol
from cpd_viewer.evaluation.evaluate import evaluate_table as evaluate_table
from cpd_viewer.evaluation.extract import ExtractionReport as ExtractionReport
from cpd_viewer.evaluation.extract import FeatureSpec as FeatureSpec
from cpd_viewer.evaluation.extract import FeatureTable as FeatureTable
from cpd_viewer.evaluation.extract import extract_features as extract_features
from cpd_viewer.evaluation.methods import FeatureError as FeatureError
from cpd_viewer.evaluation.methods import Method as Method
from cpd_viewer.evaluation.methods import MethodError as MethodError
from cpd_viewer.evaluation.methods import RegressionSettings as RegressionSettings
from cpd_viewer.evaluation.methods import available_methods as available_methods
from cpd_viewer.evaluation.methods import get_method as get_method
from cpd_viewer.evaluation.methods import register_method as register_method
from cpd_viewer.evaluation.metrics import Metrics as Metrics
from cpd_viewer.evaluation.metrics import angle_to_state as angle_to_state
from cpd_viewer.evaluation.metrics import compute_metrics as compute_metrics
from cpd_viewer.evaluation.run import evaluate_dataset as evaluate_dataset
from cpd_viewer.evaluation.run import sweep_dataset as sweep_dataset
from cpd_viewer.evaluation.run import write_json as write_json
from cpd_viewer.evaluation.splits import (
    grouped_holdout_splits as grouped_holdout_splits,
)
from cpd_viewer.evaluation.splits import grouped_kfold as grouped_kfold
from cpd_viewer.evaluation.splits import leave_one_group_out as leave_one_group_out
from cpd_viewer.model.settings import TrainingSettings as TrainingSettings

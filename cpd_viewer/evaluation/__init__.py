"""Evaluation: fastener-grouped splits, metrics in states / degrees / mm, baselines, reports."""

from cpd_viewer.evaluation.metrics import Metrics as Metrics
from cpd_viewer.evaluation.metrics import angle_to_state as angle_to_state
from cpd_viewer.evaluation.metrics import compute_metrics as compute_metrics
from cpd_viewer.evaluation.splits import grouped_holdout_splits as grouped_holdout_splits
from cpd_viewer.evaluation.splits import grouped_kfold as grouped_kfold
from cpd_viewer.evaluation.splits import leave_one_group_out as leave_one_group_out

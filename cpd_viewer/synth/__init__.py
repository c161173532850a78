"""Synthetic WJ-8 scanner: a fastener scene -> an organized structured-light scan + its known truth.

Modules: ``geometry`` (part meshes, the clip's centerline and tube), ``deform`` (per-fastener
variation, the state at a bolt angle), ``camera`` (ray-cast camera + projector, noise and
artefacts), ``scanner`` (this public API), ``dataset`` (the ``synth`` command's writer),
``template_parts`` (template point sets rendered from the nominal fastener).
"""

from cpd_viewer.synth.config import FastenerConfig as FastenerConfig
from cpd_viewer.synth.config import ScannerConfig as ScannerConfig
from cpd_viewer.synth.deform import DIRECTIONS as DIRECTIONS
from cpd_viewer.synth.deform import Fastener as Fastener
from cpd_viewer.synth.deform import FastenerState as FastenerState
from cpd_viewer.synth.deform import FastenerVariation as FastenerVariation
from cpd_viewer.synth.geometry import PART_ID as PART_ID
from cpd_viewer.synth.geometry import PARTS as PARTS
from cpd_viewer.synth.scanner import ANGLES_DEG as ANGLES_DEG
from cpd_viewer.synth.scanner import NOMINAL_T_SCAN_TEMPLATE as NOMINAL_T_SCAN_TEMPLATE
from cpd_viewer.synth.scanner import ProtocolStep as ProtocolStep
from cpd_viewer.synth.scanner import SynthScan as SynthScan
from cpd_viewer.synth.scanner import SynthTruth as SynthTruth
from cpd_viewer.synth.scanner import make_fastener as make_fastener
from cpd_viewer.synth.scanner import pose_jitter as pose_jitter
from cpd_viewer.synth.scanner import protocol as protocol
from cpd_viewer.synth.scanner import scan_fastener as scan_fastener
from cpd_viewer.synth.scanner import scan_rng as scan_rng
from cpd_viewer.synth.scanner import scan_step as scan_step
from cpd_viewer.synth.scanner import state_of as state_of
from cpd_viewer.synth.scanner import true_angle as true_angle

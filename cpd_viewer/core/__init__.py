"""The compute core: pure stages ``fn(arrays, cfg) -> Result`` (numpy, scipy, open3d, numba kernels in
``kernels``; no viser, no torch, no file I/O)."""

from cpd_viewer.core.centerline import CenterlineResult as CenterlineResult
from cpd_viewer.core.centerline import extract_centerline as extract_centerline
from cpd_viewer.core.crop import CropBox as CropBox
from cpd_viewer.core.crop import CropResult as CropResult
from cpd_viewer.core.crop import crop as crop
from cpd_viewer.core.diagnostics import Diagnostics as Diagnostics
from cpd_viewer.core.features import FeaturesResult as FeaturesResult
from cpd_viewer.core.features import cpd_features as cpd_features
from cpd_viewer.core.features import resample_sorted as resample_sorted
from cpd_viewer.core.normals import NormalsResult as NormalsResult
from cpd_viewer.core.normals import estimate_normals as estimate_normals
from cpd_viewer.core.plane import PlaneResult as PlaneResult
from cpd_viewer.core.plane import fit_plane_msac as fit_plane_msac
from cpd_viewer.core.preprocess import PreprocessResult as PreprocessResult
from cpd_viewer.core.preprocess import preprocess as preprocess
from cpd_viewer.core.registration import IcpResult as IcpResult
from cpd_viewer.core.registration import RegistrationModel as RegistrationModel
from cpd_viewer.core.registration import RegistrationResult as RegistrationResult
from cpd_viewer.core.registration import icp_multiscale as icp_multiscale
from cpd_viewer.core.registration import icp_point_to_point as icp_point_to_point
from cpd_viewer.core.registration import prepare_model as prepare_model
from cpd_viewer.core.registration import register as register

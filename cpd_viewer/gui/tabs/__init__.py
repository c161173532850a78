"""The session's panels, one module each, each with its own small state.

``scans`` (scan browser: filters, navigation, jump), ``label`` (labelling, flags, history,
hotkeys), and the side tabs ``layers``, ``pipeline``, ``model``, ``tools``, ``review``, ``template`` and
``line`` (the track manager's view of an inspection). A panel builds its
widgets on the session's ``GuiApi``, keeps the state only it needs, and reaches the rest through
its ``Session`` (the coordinator: current scan, pipeline worker, the shared ``AppContext``).
"""

from cpd_viewer.gui.tabs.label import LabelPanel as LabelPanel
from cpd_viewer.gui.tabs.layers import LayersTab as LayersTab
from cpd_viewer.gui.tabs.line import LineTab as LineTab
from cpd_viewer.gui.tabs.model import ModelTab as ModelTab
from cpd_viewer.gui.tabs.pipeline import PARAM_RANGES as PARAM_RANGES
from cpd_viewer.gui.tabs.pipeline import PipelineTab as PipelineTab
from cpd_viewer.gui.tabs.scans import ScanBrowser as ScanBrowser
from cpd_viewer.gui.tabs.template import TemplateTab as TemplateTab
from cpd_viewer.gui.tabs.tools import ToolsTab as ToolsTab

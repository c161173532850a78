"""The web app (viser): stage layers, live parameters, labelling, retraining. Imports viser.

``ViewerApp`` draws results and sends user intents; the pipeline (``cpd_viewer.pipeline``), the
store (``cpd_viewer.store``) and training (``cpd_viewer.workspace``) do the work.
"""

from cpd_viewer.gui.app import ViewerApp as ViewerApp
from cpd_viewer.gui.app import serve as serve
from cpd_viewer.gui.session import Session as Session

"""The line (issue 10): batches of scans on dask.distributed, inspections over time, the track
manager's view.

- ``items``: what a batch runs over (manifests with positions, folders, scan files).
- ``jobs``: the tasks dask workers run (hash a scan; read + pipeline + feature set).
- ``batch``: ``run_batch``: the parent, one writer of the feature cache and the store.
- ``status``: per fastener of an inspection: estimate, change since the last one, alerts.
- ``export``: CSV and Parquet tables.
- ``strip``: the line strip and the plots as SVG; ``report``: the maintenance list (CSV + HTML).

The store side is ``cpd_viewer.store.line`` (fasteners by position, inspections, estimates).
Importing this package imports no dask, numpy-heavy code or torch; each module imports what it
needs.
"""

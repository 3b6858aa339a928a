"""The supervision app: FastAPI and the dashboard, the workflow, the records, the 3D view."""

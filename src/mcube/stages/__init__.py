"""Pipeline stages: plain functions from Volume/Mesh to Mesh."""

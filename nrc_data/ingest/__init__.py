"""Importers: posed image sequences from other sources into the frame dataset of the contract
(one scene, one video, frames in the source's order), and an exporter back out."""

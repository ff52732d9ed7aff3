"""geom"""

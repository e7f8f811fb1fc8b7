"""kinecal.solvers"""

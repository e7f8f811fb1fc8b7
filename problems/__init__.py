"""kinecal.problems"""

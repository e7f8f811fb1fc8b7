"""kinecal.studies"""

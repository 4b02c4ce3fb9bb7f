"""animateme.nn"""

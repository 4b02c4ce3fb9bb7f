"""animateme.export"""

"""animateme.data"""

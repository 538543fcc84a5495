"""placeholder"""
def add_clouds_arguments(p):
    pass

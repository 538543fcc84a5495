"""placeholder"""
def add_bag_arguments(p):
    pass

"""The clouds: readers of datasets, folders and bags (readers), and the views a robot's camera
gives of an object (views).
"""

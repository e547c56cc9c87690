from setuptools import find_packages, setup

package_name = 'needle_igtl'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    tests_require=['pytest'],  # colcon test runs pytest (setup.cfg [tool:pytest])
    maintainer='Needle steering developers',
    maintainer_email='needle-steering@example.org',
    description='OpenIGTLink in (PLUS Server) and out (3D Slicer), a video source, a bag served '
                'over OpenIGTLink.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'igtl_source = needle_igtl.igtl_source_node:main',
            'igtl_sink = needle_igtl.igtl_sink_node:main',
            'video_source = needle_igtl.video_source_node:main',
            'needle_igtl_serve = needle_igtl.serve:main',
        ],
    },
)

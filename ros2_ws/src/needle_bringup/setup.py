from glob import glob

from setuptools import find_packages, setup

package_name = 'needle_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', ['config/declared_parameters.json']),
        ('share/' + package_name + '/config/scenarios', glob('config/scenarios/*.yaml')),
        ('share/' + package_name + '/config/foxglove', glob('config/foxglove/*.json')),
    ],
    install_requires=['setuptools'],
    tests_require=['pytest'],  # colcon test runs pytest (setup.cfg [tool:pytest])
    zip_safe=True,
    maintainer='Needle steering developers',
    maintainer_email='needle-steering@example.org',
    description='Launcher, scenarios, parameter table and soak runs of the graph.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'needle_launch = needle_bringup.launcher:main',
            'needle_soak = needle_bringup.soak:main',
        ],
    },
)

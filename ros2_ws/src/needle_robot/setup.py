from setuptools import find_packages, setup

package_name = 'needle_robot'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    tests_require=['pytest'],  # colcon test runs pytest (setup.cfg [tool:pytest])
    zip_safe=True,
    maintainer='Needle steering developers',
    maintainer_email='needle-steering@example.org',
    description='Robot driver: driver core, safety policy, flip plan, actuator protocol, node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'robot_driver = needle_robot.robot_driver_node:main',
        ],
    },
)

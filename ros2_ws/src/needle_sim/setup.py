from setuptools import find_packages, setup

package_name = 'needle_sim'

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
    description='Simulated stages (an Actuators backend), needle-tissue plant, ultrasound sim.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'plant = needle_sim.plant_node:main',
            'us_sim = needle_sim.us_sim_node:main',
        ],
        # the simulated stages as the robot driver's actuators (its `actuators` parameter)
        'needle_robot.actuators': [
            'sim = needle_sim.stages:SimStages',
        ],
    },
)

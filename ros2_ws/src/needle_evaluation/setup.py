from setuptools import find_packages, setup

package_name = 'needle_evaluation'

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
    description='In-process closed-loop harness and seeded evaluation of the stack.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'needle_evaluate = needle_evaluation.evaluate:main',
            'needle_sim_loop = needle_evaluation.harness:main',
            'needle_eval_tracker = needle_evaluation.eval_tracker:main',
            'needle_calibration_run = needle_evaluation.calibration:main',
            'needle_dump_runs = needle_evaluation.dump:main',
        ],
    },
)
